"""Velocity-only reference series (e.g. a theodolite summary ``DATE, velocity_md``) and their
comparison with the image velocities of a zone or of the image points near a position.

A reference table has no coordinates: per row a velocity (m/day unless ``units`` says
otherwise) and either an interval (``t_start``/``t_end`` columns, synonyms ``from``/``to``,
``von``/``bis`` ...) or one time (``time``/``date``/``DATE`` + ``TIME`` ...), optionally a
series label (``point_id`` column) and a ``zone`` column. Columns and times are read as for
surveys (:mod:`survey_table`: names without case and by synonym, any mix of offsets, naive
times local in ``timezone``). With one time per row, a row's velocity is the mean over the
interval from the previous row of the same series to this row (as in a summary whose
velocity is the step since the last measurement / elapsed days); the first row of each
series opens the first interval and is not compared. Empty velocity cells are skipped (in the
one-time form the row still ends the previous interval); other unreadable cells drop their
row with a warning.

Comparison rule (:func:`compare_reference`): the image velocity of an image interval is the
median ``v3d_m_per_day`` (or ``vh_m_per_day`` for ``component = "horizontal"``) of the
selected grid tracks (not outliers) over that interval. A reference interval takes the
image intervals that overlap it, weighted by the overlap duration (``coverage`` = covered
fraction of the reference interval, ``match = "overlap"``); without any overlap it takes
the image interval whose mid-time is nearest its own mid-time, when they are at most
``tolerance_days`` apart (``match = "nearest"``); else no image velocity (``match =
"none"``). Selection: the zone named by ``zone`` (or by the row's zone column), or the grid
tracks starting within ``radius_m`` of ``position`` (E, N in the project CRS).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import InputError, MissingFileError
from .survey_table import find_column, joined_text, parse_times, time_columns
from .validation import _numeric, _read_table

#: velocity units -> factor to m/day
VELOCITY_UNITS = {"m/day": 1.0, "cm/day": 0.01, "mm/day": 0.001, "m/year": 1.0 / 365.25}
#: image velocity column per component
COMPONENTS = {"3d": "v3d_m_per_day", "horizontal": "vh_m_per_day"}
#: columns of a read series
SERIES_COLUMNS = ("series", "zone", "t_start", "t_end", "dt_days", "v_ref_m_per_day")
#: columns of the comparison table (reference_comparison.csv)
COMPARISON_COLUMNS = (
    "series",
    "selection",
    "t_start",
    "t_end",
    "dt_days",
    "v_ref_m_per_day",
    "v_img_m_per_day",
    "v_img_p25_m_per_day",
    "v_img_p75_m_per_day",
    "diff_m_per_day",
    "diff_pct",
    "n_image_intervals",
    "n_tracks",
    "coverage",
    "match",
    "note",
)


class ReferenceRowWarning(UserWarning):
    """Some reference rows were dropped (the message lists row numbers and why)."""


@dataclass(frozen=True)
class Selection:
    """Which image velocities a series is compared with: a zone name, or the grid tracks
    starting within ``radius_m`` of ``position`` (E, N, project CRS, m)."""

    zone: str | None = None
    position: tuple[float, float] | None = None
    radius_m: float = 20.0

    def label(self) -> str:
        if self.position is not None:
            return (
                f"within {self.radius_m:g} m of E {self.position[0]:.1f}, N {self.position[1]:.1f}"
            )
        return f"zone {self.zone}"


def read_reference_series(
    path,
    *,
    columns: dict | None = None,
    time_format: str | None = None,
    dayfirst: bool | None = None,
    timezone: str = "Europe/Zurich",
    units: str = "m/day",
    name: str | None = None,
    key: str = "validation.reference",
) -> pd.DataFrame:
    """Read a velocity-only table -> DataFrame[series, zone, t_start, t_end, dt_days,
    v_ref_m_per_day] (times tz-aware in ``timezone``, velocities m/day).

    ``columns``: our name (``time``, ``t_start``, ``t_end``, ``velocity``, ``point_id``,
    ``zone``) -> the file's column(s). ``series``: the point_id column, else ``name``, else
    the file stem; ``zone``: the zone column or None. Rows with an unreadable time or
    velocity are dropped with a ReferenceRowWarning naming the rows; InputError (naming
    the file, the key and the column) when a column is missing or nothing is left.
    """
    path = Path(path)
    if not path.exists():
        raise MissingFileError("reference series file not found", path=path, key=f"{key}.path")
    if units not in VELOCITY_UNITS:
        raise InputError(
            f"unknown units {units!r}; expected one of {list(VELOCITY_UNITS)}",
            path=path,
            key=f"{key}.units",
        )
    columns = dict(columns or {})
    known = ("time", "t_start", "t_end", "velocity", "point_id", "zone")
    unknown = set(columns) - set(known)
    if unknown:
        raise InputError(
            f"unknown keys {sorted(unknown)} in the column mapping; expected some of {list(known)}",
            path=path,
            key=f"{key}.columns",
        )
    df, _ = _read_table(path, None)
    df = df.reset_index(drop=True)
    ck = f"{key}.columns"
    vcol = find_column(df, "velocity", columns=columns, path=path, key=ck)
    if vcol is None:
        raise InputError(
            f"no column for 'velocity' (m/day); the file has {list(df.columns)}; "
            'give columns = { velocity = "<file column>" }',
            path=path,
            key=f"{ck}.velocity",
        )
    start = time_columns(df, columns=columns, path=path, key=ck, ours="t_start")
    end = time_columns(df, columns=columns, path=path, key=ck, ours="t_end")
    single = None
    if start is None or end is None:
        if (start is None) != (end is None) and ("t_start" in columns or "t_end" in columns):
            raise InputError("give both t_start and t_end, or one time column", path=path, key=ck)
        single = time_columns(df, columns=columns, path=path, key=ck)
        if single is None:
            raise InputError(
                f"no time column (time, date, or t_start + t_end); the file has "
                f'{list(df.columns)}; give columns = {{ time = "<file column>" }}',
                path=path,
                key=f"{ck}.time",
            )
    if len(df) == 0:
        raise InputError("the reference series has no rows", path=path, key=f"{key}.path")
    line0 = 2 if path.suffix.lower() in (".csv", ".txt", ".tsv") else 1
    opts = dict(timezone=timezone, time_format=time_format, dayfirst=dayfirst)
    opts.update(path=path, line0=line0, key=key)  # where errors point
    reasons: dict[int, list[str]] = {}

    def times(cols):
        t, bad = parse_times(joined_text(df, cols), column=" + ".join(cols), **opts)
        for i, r in bad.items():
            reasons.setdefault(i, []).append(f"{' + '.join(cols)}: {r}")
        return t

    v = _numeric(df[vcol[0]]) * VELOCITY_UNITS[units]
    empty_v = joined_text(df, vcol).to_numpy() == ""
    for i in np.flatnonzero(~np.isfinite(v) & ~empty_v):
        reasons.setdefault(int(i), []).append(f"non-numeric {vcol[0]} {df[vcol[0]].iloc[i]!r}")
    if single is None:  # an interval without a velocity is not compared
        for i in np.flatnonzero(empty_v):
            reasons.setdefault(int(i), [])
    pid = find_column(df, "point_id", columns=columns, path=path, key=ck)
    zcol = find_column(df, "zone", columns=columns, path=path, key=ck)
    label = name or path.stem
    out = pd.DataFrame(
        {
            "series": df[pid[0]].astype(str).str.strip() if pid else label,
            "zone": df[zcol[0]].astype(str).str.strip() if zcol else None,
            "v_ref_m_per_day": v,
            "_row": np.arange(len(df)),
        }
    )
    if single is None:
        out["t_start"], out["t_end"] = times(start), times(end)
    else:
        out["t_end"] = times(single)
    keep = np.ones(len(df), dtype=bool)
    keep[list(reasons)] = False
    told = {i: r for i, r in reasons.items() if r}
    if told or not keep.any():
        listed = "; ".join(f"row {i + line0}: {', '.join(r)}" for i, r in sorted(told.items())[:20])
        more = f" (and {len(told) - 20} more)" if len(told) > 20 else ""
        if not keep.any():
            raise InputError(
                f"no usable reference row: {listed or 'no velocity given'}{more}",
                path=path,
                key=f"{key}.path",
            )
        warnings.warn(
            f"{path}: {len(told)} reference rows dropped: {listed}{more}",
            ReferenceRowWarning,
            stacklevel=2,
        )
    out = out[keep]
    if single is not None:  # one time per row: the interval since the previous row
        out = out.sort_values(["series", "t_end"], kind="stable")
        out["t_start"] = out.groupby("series", sort=False)["t_end"].shift(1)
        out = out[out["t_start"].notna() & np.isfinite(out["v_ref_m_per_day"])]
    out = out.copy()
    out["t_start"] = pd.to_datetime(out["t_start"], utc=True).dt.tz_convert(timezone)
    out["t_end"] = pd.to_datetime(out["t_end"], utc=True).dt.tz_convert(timezone)
    out["dt_days"] = (out["t_end"] - out["t_start"]).dt.total_seconds() / 86400.0
    bad = out[out["dt_days"] <= 0]
    if len(bad):
        rows = [int(r) + line0 for r in bad["_row"][:10]]
        raise InputError(
            f"rows {rows}: the interval end is not after its start (or two rows "
            "of one series share a time)",
            path=path,
            key=f"{key}.path",
        )
    if out.empty:
        raise InputError(
            "no reference interval: with one time per row a series needs at least two rows",
            path=path,
            key=f"{key}.path",
        )
    return (
        out[list(SERIES_COLUMNS)]
        .sort_values(["series", "t_start"], kind="stable")
        .reset_index(drop=True)
    )


def image_interval_velocities(
    velocities: pd.DataFrame, selection: Selection, *, component: str = "3d"
) -> pd.DataFrame:
    """Per image interval of the selected grid tracks -> DataFrame[t_start, t_end, median,
    p25, p75, n] (m/day; outliers left out). Empty when nothing is selected."""
    col = COMPONENTS[component]
    v = velocities
    if "kind" in v.columns:
        v = v[v["kind"] == "grid"]
    if "outlier" in v.columns:
        v = v[~v["outlier"].fillna(False).astype(bool)]
    v = v[np.isfinite(v[col].to_numpy(float))]
    if selection.position is not None:
        e, n = selection.position
        v = v[np.hypot(v["E"] - e, v["N"] - n) <= selection.radius_m]
    else:
        v = v[v["zone"].astype(str) == str(selection.zone)]
    rows = [
        {
            "t_start": ts,
            "t_end": te,
            "median": float(np.median(g[col])),
            "p25": float(np.percentile(g[col], 25)),
            "p75": float(np.percentile(g[col], 75)),
            "n": int(len(g)),
        }
        for (ts, te), g in v.groupby(["t_start", "t_end"], sort=True)
    ]
    return pd.DataFrame(rows, columns=["t_start", "t_end", "median", "p25", "p75", "n"])


def _days(t) -> np.ndarray:
    return (
        pd.to_datetime(pd.Series(t), utc=True)
        .astype("datetime64[us, UTC]")
        .astype("int64")
        .to_numpy()
        / 86400e6
    )


def compare_reference(
    series: pd.DataFrame,
    velocities: pd.DataFrame,
    *,
    selection: Selection | None = None,
    component: str = "3d",
    tolerance_days: float = 3.5,
    path=None,
    key: str = "validation.reference",
) -> pd.DataFrame:
    """Compare a reference series (:func:`read_reference_series`) with the image velocities
    (the kinematics ``velocities`` table) -> one row per reference interval, columns
    COMPARISON_COLUMNS (diff = image - reference, m/day; diff_pct relative to the reference).

    ``selection``: which image velocities (module docstring); None uses each row's zone.
    Rule for matching intervals: the module docstring. InputError (naming ``path`` and
    ``key``) when a row has no zone and no selection is given.
    """
    if component not in COMPONENTS:
        raise InputError(
            f"unknown component {component!r}; expected one of {list(COMPONENTS)}",
            path=path,
            key=f"{key}.component",
        )
    cache: dict[Selection, pd.DataFrame] = {}
    rows = []
    for r in series.itertuples(index=False):
        sel = selection
        if sel is None:
            if r.zone is None or (isinstance(r.zone, float) and np.isnan(r.zone)):
                raise InputError(
                    'the reference series names no zone; give zone = "moving" '
                    "(a zone of [zones]) or position = [E, N]",
                    path=path,
                    key=f"{key}.zone",
                )
            sel = Selection(zone=str(r.zone))
        if sel not in cache:
            cache[sel] = image_interval_velocities(velocities, sel, component=component)
        img = cache[sel]
        a, b = _days([r.t_start, r.t_end])
        row = {
            "series": r.series,
            "selection": sel.label(),
            "t_start": r.t_start,
            "t_end": r.t_end,
            "dt_days": r.dt_days,
            "v_ref_m_per_day": r.v_ref_m_per_day,
            "n_image_intervals": 0,
            "n_tracks": 0,
            "coverage": 0.0,
            "match": "none",
            "note": "",
        }
        if img.empty:
            rows.append({**row, "note": f"no image velocities in {sel.label()}"})
            continue
        s, e = _days(img["t_start"]), _days(img["t_end"])
        overlap = np.clip(np.minimum(e, b) - np.maximum(s, a), 0.0, None)
        use = overlap > 0
        if use.any():
            w = overlap[use]
            row.update(match="overlap", coverage=float(min(w.sum() / (b - a), 1.0)))
        else:
            gap = np.abs(0.5 * (s + e) - 0.5 * (a + b))
            k = int(np.argmin(gap))
            if gap[k] > tolerance_days:
                rows.append({**row, "note": f"no image interval within {tolerance_days} days"})
                continue
            use = np.zeros(len(img), dtype=bool)
            use[k] = True
            w = np.ones(1)
            row["match"] = "nearest"
        g = img[use]
        for q, c in (
            ("median", "v_img_m_per_day"),
            ("p25", "v_img_p25_m_per_day"),
            ("p75", "v_img_p75_m_per_day"),
        ):
            row[c] = float(np.sum(w * g[q].to_numpy()) / w.sum())
        row.update(n_image_intervals=int(use.sum()), n_tracks=int(g["n"].min()))
        row["diff_m_per_day"] = row["v_img_m_per_day"] - r.v_ref_m_per_day
        row["diff_pct"] = (
            100.0 * row["diff_m_per_day"] / r.v_ref_m_per_day if r.v_ref_m_per_day else np.nan
        )
        rows.append(row)
    out = pd.DataFrame(rows)
    for c in COMPARISON_COLUMNS:
        if c not in out.columns:
            out[c] = np.nan
    return out[list(COMPARISON_COLUMNS)]


__all__ = [
    "VELOCITY_UNITS",
    "COMPONENTS",
    "SERIES_COLUMNS",
    "COMPARISON_COLUMNS",
    "ReferenceRowWarning",
    "Selection",
    "read_reference_series",
    "image_interval_velocities",
    "compare_reference",
]
