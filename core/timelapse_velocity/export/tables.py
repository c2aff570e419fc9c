"""CSV tables: validation.csv, per-zone interval summaries; ISO 8601 times with offsets."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import InputError, require_columns
from ..io_utils import atomic_write_text
from ..validation import VALIDATION_COLUMNS

SUMMARY_COLUMNS = (
    "zone",
    "interval",
    "t_start",
    "t_end",
    "dt_days",
    "n",
    "median_m_per_day",
    "mean_m_per_day",
    "p25_m_per_day",
    "p75_m_per_day",
    "n_above_lod",
)


def _iso(value) -> str:
    """ISO 8601 with offset for a tz-aware time ('' for missing)."""
    if value is None or (not isinstance(value, (pd.Timestamp, datetime)) and pd.isna(value)):
        return ""
    ts = pd.Timestamp(value)
    if ts is pd.NaT:
        return ""
    if ts.tzinfo is None:
        raise InputError(f"naive time {ts} in a table; expected timezone-aware times")
    return ts.isoformat()


def format_times(df: pd.DataFrame) -> pd.DataFrame:
    """Copy of ``df`` with every datetime column (or object column of timestamps) as ISO
    8601 strings with offset, e.g. ``2022-06-06T12:00:00+02:00``. Naive times are an error."""
    out = df.copy()
    for c in out.columns:
        s = out[c]
        is_dt = pd.api.types.is_datetime64_any_dtype(s)
        if not is_dt and s.dtype == object:
            nonnull = s.dropna()
            is_dt = (
                len(nonnull) > 0
                and nonnull.map(lambda x: isinstance(x, (pd.Timestamp, datetime))).all()
            )
        if is_dt:
            try:
                out[c] = s.map(_iso).astype(object)
            except InputError as exc:
                raise InputError(f"column {c!r}: {exc}", key=c) from None
    return out


def write_csv(path, df: pd.DataFrame, *, float_format: str | None = None) -> Path:
    """Write ``df`` as UTF-8 CSV atomically (no index, times ISO 8601 with offset)."""
    path = Path(path)
    try:
        text = format_times(df).to_csv(index=False, float_format=float_format, lineterminator="\n")
    except InputError as exc:
        raise InputError(str(exc), path=path) from None
    atomic_write_text(path, text)
    return path


def order_validation(validation: pd.DataFrame) -> pd.DataFrame:
    """Validation columns in the stable §5 order first (missing ones added empty), then extras."""
    v = validation.copy()
    for c in VALIDATION_COLUMNS:
        if c not in v.columns:
            v[c] = np.nan
    return v[list(VALIDATION_COLUMNS) + [c for c in v.columns if c not in VALIDATION_COLUMNS]]


def write_validation_csv(path, validation: pd.DataFrame) -> Path:
    """Write ``validation.csv`` (one row per survey point, plus the MAE row); an empty frame
    (no survey) gives a header-only file with the stable columns."""
    if len(validation) and "point_id" not in validation.columns:
        raise InputError("validation frame lacks 'point_id'", path=path, key="point_id")
    return write_csv(path, order_validation(validation))


def zone_weekly_summary(velocities: pd.DataFrame) -> pd.DataFrame:
    """Per zone and interval (t_start, t_end): n, median, mean, p25, p75 of v3d (m/day).

    Outlier rows are left out. ``interval`` is the ISO label ``t_start/t_end``;
    ``n_above_lod`` counts rows above the LoD (NaN without an ``above_lod`` column).
    Rows are sorted by zone then t_start.
    """
    need = ("zone", "t_start", "t_end", "v3d_m_per_day")
    require_columns(velocities, need, "velocities")
    v = velocities
    if "outlier" in v.columns:
        v = v.loc[~v["outlier"].fillna(False).astype(bool)]
    v = v.loc[np.isfinite(v["v3d_m_per_day"].to_numpy(float))]
    rows = []
    for (zone, ts, te), g in v.groupby(["zone", "t_start", "t_end"], sort=True, dropna=False):
        x = g["v3d_m_per_day"].to_numpy(float)
        rows.append(
            {
                "zone": zone,
                "interval": f"{_iso(ts)}/{_iso(te)}",
                "t_start": ts,
                "t_end": te,
                "dt_days": (te - ts) / pd.Timedelta(days=1),
                "n": int(len(x)),
                "median_m_per_day": float(np.median(x)),
                "mean_m_per_day": float(np.mean(x)),
                "p25_m_per_day": float(np.percentile(x, 25)),
                "p75_m_per_day": float(np.percentile(x, 75)),
                "n_above_lod": (
                    int(g["above_lod"].fillna(False).astype(bool).sum())
                    if "above_lod" in g
                    else np.nan
                ),
            }
        )
    return pd.DataFrame(rows, columns=list(SUMMARY_COLUMNS))


def write_text_tracks(folder, tracks: pd.DataFrame, stems) -> list[Path]:
    """The original workflow's per-frame text files ``<folder>/<stem>_raw_points<k>.txt``:
    per batch, the raw positions ``x y`` (px) of its grid points in its k-th frame (k from
    1), named after the stem of the batch's first frame (``stems``: frame -> image stem)."""
    folder = Path(folder)
    outs = []
    g = tracks[tracks["kind"] == "grid"]
    for _, gb in g.groupby("batch"):
        fr = sorted(gb["frame"].unique())
        stem = stems[fr[0]]
        for k, f in enumerate(fr, start=1):
            rows = gb[gb["frame"] == f].sort_values("point_index")
            text = "".join(f"{x:.18e} {y:.18e}\n" for x, y in zip(rows["x_raw"], rows["y_raw"]))
            path = folder / f"{stem}_raw_points{k}.txt"
            atomic_write_text(path, text)
            outs.append(path)
    return outs
