"""Validation against GNSS / total-station (TS) surveys: reading, matching, comparison.

Survey tables are read into ``DataFrame[point_id, time (tz-aware), E, N, H, source]`` in the
project CRS (default EPSG:2056, metres). :func:`validate` compares each survey point with the
image trajectory of the same point (median trajectory of the 5x5 patch tracked around it,
already back-projected) and returns the rows of ``validation.csv`` (docs/ARCHITECTURE.md §5), the
quantities of Hendrickx et al.'s Table 2, plus a mean-absolute-error row ``point_id="MAE"``.

Movement vector of a trajectory: the projection of (last - first matched position) on its
3D line fitted by SVD (principal axis of the centred points); for a straight trajectory that
equals last - first. ``sd_line_*_m``: root mean square of the perpendicular distances of the
matched positions to that line (the SD of the residuals about the line).
"""

from __future__ import annotations

import csv
import logging
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
from pyproj import Transformer

from .crs import get_crs, transform_xyz
from .errors import InputError, MissingFileError
from .survey_table import XY_NAMES, find_column, joined_text, parse_times, time_columns

#: how survey epochs are paired with image epochs (:func:`match_epochs`, ``[validation] match``)
MATCH_MODES = ("nearest", "interpolate")

log = logging.getLogger(__name__)

SECONDS_PER_DAY = 86400.0
OUR_COLUMNS = ("point_id", "time", "E", "N", "H", "source")
UNIT_FACTORS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "km": 1000.0}
#: the column order of validation.csv (docs/ARCHITECTURE.md §5); extra columns follow
VALIDATION_COLUMNS = [
    "point_id",
    "source",
    "n_epochs",
    "first",
    "last",
    "sd_line_ref_m",
    "sd_line_img_m",
    "diff_x_m",
    "diff_y_m",
    "diff_z_m",
    "diff_total_m",
    "diff_direction_deg",
    "centroid_offset_m",
    "v_ref_m_per_day",
    "v_img_m_per_day",
]
#: plausible orthometric heights (m); outside -> wrong units.
H_RANGE = (-500.0, 9000.0)


class SurveyRowWarning(UserWarning):
    """Some survey rows were dropped (the message lists row numbers and why)."""


def _delimiter(path: Path) -> str:
    """The CSV delimiter among , ; tab | (sniffed from the first lines), else runs of
    whitespace when the header has any, else ','. (Sniffing any character splits a
    one-column file at a letter.)"""
    try:
        with open(path, encoding="utf-8-sig", errors="replace", newline="") as fh:
            sample = fh.read(65536)
    except OSError:
        return ","
    try:
        return csv.Sniffer().sniff(sample, delimiters=",;\t|").delimiter
    except csv.Error:
        header = sample.splitlines()[0] if sample.strip() else ""
        return r"\s+" if len(header.split()) > 1 else ","


def _read_table(path: Path, layer=None) -> tuple[pd.DataFrame, object]:
    """CSV/TXT via pandas (delimiter sniffed, BOM stripped); else any OGR layer -> (df, crs)."""
    if path.suffix.lower() in (".csv", ".txt", ".tsv"):
        try:
            df = pd.read_csv(
                path,
                sep=_delimiter(path),
                engine="python",
                encoding="utf-8-sig",
                dtype=str,
                skipinitialspace=True,
            )
        except Exception as exc:
            raise InputError(
                f"cannot read the survey as CSV ({exc})", path=path, key="validation.path"
            ) from None
        return df, None
    import geopandas as gpd

    try:
        gdf = gpd.read_file(path, layer=layer)
    except Exception as exc:
        raise InputError(
            f"cannot read the survey as a vector layer ({exc})", path=path, key="validation.path"
        ) from None
    df = pd.DataFrame(gdf.drop(columns=gdf.geometry.name))
    geom = gdf.geometry
    if len(gdf) and geom.notna().all() and (geom.geom_type == "Point").all():
        df["__x"], df["__y"] = geom.x.to_numpy(), geom.y.to_numpy()
        df["__z"] = geom.z.to_numpy() if geom.has_z.all() else np.nan
    return df, gdf.crs


def _resolve(df: pd.DataFrame, columns: dict, ours: str, path: Path):
    """File column(s) for our name: the mapping, else a name or synonym matched without case
    (survey_table.find_column; ``time`` may join a date and a time-of-day column), else the
    point geometry of a vector layer (E/N/H)."""
    if ours == "time":
        return time_columns(df, columns=columns, path=path)
    found = find_column(df, ours, columns=columns, path=path)
    if found is not None:
        return found
    fallback = {"E": "__x", "N": "__y", "H": "__z"}.get(ours)
    if fallback in df.columns:
        return [fallback]
    return None


def _numeric(values: pd.Series) -> np.ndarray:
    """Cells -> float64 (decimal commas like ``628000,50`` accepted; NaN when not a number)."""
    text = values.astype(object).where(values.notna(), "").astype(str).str.strip()
    text = text.str.replace(r"^([+-]?\d+),(\d+)$", r"\1.\2", regex=True)
    return pd.to_numeric(text, errors="coerce").to_numpy(float)


def _assign_xy(df: pd.DataFrame, columns: dict, crs_obj, factor: float, path: Path):
    """(E column, N column) for a file with ``X``/``Y`` columns and no E/N names, or None.

    Which is the easting follows the values: the assignment whose median values lie in the
    CRS area of use (:func:`_area_bounds`) wins; when both or neither do, Swiss CRSs
    (CH1903 / CH1903+) take ``Y`` = easting, ``X`` = northing, other CRSs ``X`` = easting."""
    x = find_column(df, "x", names=XY_NAMES["x"])
    y = find_column(df, "y", names=XY_NAMES["y"])
    if x is None or y is None or "E" in columns or "N" in columns:
        return None
    xv, yv = _numeric(df[x[0]]) * factor, _numeric(df[y[0]]) * factor
    swiss = "CH1903" in (crs_obj.name or "")
    b = _area_bounds(crs_obj)
    fits = {}
    if b is not None and np.isfinite(xv).any() and np.isfinite(yv).any():
        xmin, ymin, xmax, ymax = b
        mx, my = 0.1 * (xmax - xmin), 0.1 * (ymax - ymin)

        def inside(e, n):
            me, mn = np.nanmedian(e), np.nanmedian(n)
            return xmin - mx <= me <= xmax + mx and ymin - my <= mn <= ymax + my

        fits = {"yx": inside(yv, xv), "xy": inside(xv, yv)}
    if fits.get("yx") and not fits.get("xy"):
        pick = "yx"
    elif fits.get("xy") and not fits.get("yx"):
        pick = "xy"
    else:
        pick = "yx" if swiss else "xy"
    e, n = (y[0], x[0]) if pick == "yx" else (x[0], y[0])
    log.info(
        "%s: column %s read as easting and %s as northing (%s)",
        path,
        e,
        n,
        "their values fit the area of use of " + crs_obj.name
        if fits.get(pick)
        else ("Swiss convention" if swiss else "X = easting convention"),
    )
    return e, n


def _area_bounds(crs_obj):
    """Projected (xmin, ymin, xmax, ymax) of the CRS area of use, or None."""
    aou = crs_obj.area_of_use
    if aou is None or not crs_obj.is_projected:
        return None
    tr = Transformer.from_crs("EPSG:4326", crs_obj, always_xy=True)
    return tr.transform_bounds(aou.west, aou.south, aou.east, aou.north)


def _check_units(E, N, H, crs_obj, path, cols):
    """InputError naming file and column when values look like wrong units or swapped axes."""
    b = _area_bounds(crs_obj)
    if b is not None:
        xmin, ymin, xmax, ymax = b
        mx, my = 0.1 * (xmax - xmin), 0.1 * (ymax - ymin)
        e_in = (E >= xmin - mx) & (E <= xmax + mx)
        n_in = (N >= ymin - my) & (N <= ymax + my)
        if not (e_in.all() and n_in.all()):
            swapped = (N >= xmin - mx) & (N <= xmax + mx) & (E >= ymin - my) & (E <= ymax + my)
            if swapped.mean() > 0.5:
                raise InputError(
                    f"easting/northing look swapped: column {cols['E']} holds values like "
                    f"{np.nanmedian(E):.1f} (northing range of {crs_obj.name}) and "
                    f"{cols['N']} values like {np.nanmedian(N):.1f}; map them in project.toml "
                    f'with [validation] columns = {{ E = "{cols["N"]}", N = "{cols["E"]}" }}'
                    f" (read_survey: columns={{'E': {cols['N']!r}, 'N': {cols['E']!r}}}); in "
                    "Swiss LV03/LV95 tables Y is the easting and X the northing",
                    path=path,
                    key="validation.columns.E",
                )
            bad_col = cols["E"] if not e_in.all() else cols["N"]
            vals = E if not e_in.all() else N
            med = float(np.nanmedian(vals))
            hint = ""
            for unit, f in (("km", 1000.0), ("mm", 0.001), ("cm", 0.01)):
                v = vals * f
                lo, hi = (xmin - mx, xmax + mx) if bad_col == cols["E"] else (ymin - my, ymax + my)
                if np.nanmedian(v) >= lo and np.nanmedian(v) <= hi:
                    hint = f"; the values look like {unit} (give units={unit!r})"
                    break
            raise InputError(
                f"column {bad_col} holds values like {med:.3f}, outside the area of use of "
                f"{crs_obj.name} ([{xmin:.0f}, {xmax:.0f}] x [{ymin:.0f}, {ymax:.0f}] m){hint}; "
                "expected metres in the declared CRS",
                path=path,
                key="validation.crs",
            )
    fh = H[np.isfinite(H)]
    if fh.size and (fh.min() < H_RANGE[0] or fh.max() > H_RANGE[1]):
        raise InputError(
            f"column {cols['H']} holds heights like {np.median(fh):.3f}, outside "
            f"{H_RANGE} m; expected metres (wrong units?)",
            path=path,
            key="validation.columns.H",
        )


def read_survey(
    path,
    *,
    crs,
    project_crs: str = "EPSG:2056",
    columns: dict | None = None,
    time_format: str | None = None,
    dayfirst: bool | None = None,
    timezone: str = "Europe/Zurich",
    source: str | None = None,
    units: str = "m",
    layer=None,
) -> pd.DataFrame:
    """Read GNSS/TS survey points -> DataFrame[point_id, time, E, N, H, source] (project CRS).

    path: CSV (delimiter sniffed) or any OGR vector layer (point geometry used when E/N/H
    columns are absent; the layer's own CRS wins over ``crs``). columns: our name -> the
    file's column name(s); ``time`` may map to a list joined with a space (e.g.
    ``["DATE", "TIME GPS"]``). Unmapped columns are found by name without case and by
    common synonyms (survey_table.SYNONYMS: ``Punkt``, ``Datum``, ``Easting``, ``Hochwert``,
    ``Z`` ...); a date and a time-of-day column are joined; ``X``/``Y`` columns are
    assigned to easting/northing by the CRS area of use (Swiss: ``Y`` = easting). Without a
    point_id column every row gets ``source`` (or the file stem) as point_id. Times: any
    mix of offsets and ``Z``; naive times are local in ``timezone`` (DST applied; a
    skipped or repeated local hour is an InputError); ``dayfirst`` None guesses the day /
    month order (survey_table.parse_times). ``units`` scales the coordinates to metres
    before the transform (crs.transform_xyz).

    Rows with an unparseable time or a non-numeric coordinate are dropped with a
    SurveyRowWarning listing the row numbers (1-based file lines, header = line 1) and why;
    InputError when none is left, and when the values look like wrong units or swapped axes.
    """
    path = Path(path)
    if not path.exists():
        raise MissingFileError("survey file not found", path=path, key="validation.path")
    columns = dict(columns or {})
    unknown = set(columns) - set(OUR_COLUMNS)
    if unknown:
        raise InputError(
            f"unknown keys {sorted(unknown)} in the column mapping; expected "
            f"some of {list(OUR_COLUMNS)}",
            path=path,
            key="validation.columns",
        )
    if units not in UNIT_FACTORS:
        raise InputError(
            f"unknown units {units!r}; expected one of {list(UNIT_FACTORS)}",
            path=path,
            key="validation.units",
        )
    df, file_crs = _read_table(path, layer)
    df = df.reset_index(drop=True)
    if (
        file_crs is not None
        and crs is not None
        and not get_crs(crs, path=path, key="validation.crs").equals(file_crs)
    ):
        log.warning(
            "%s carries its own CRS (%s); it wins over validation.crs = %s",
            path,
            file_crs.to_string(),
            crs,
        )
    src_crs = file_crs if file_crs is not None else get_crs(crs, path=path, key="validation.crs")
    src_crs = get_crs(src_crs, path=path, key="validation.crs")
    f = UNIT_FACTORS[units]
    cols = {ours: _resolve(df, columns, ours, path) for ours in ("time", "E", "N", "H")}
    if cols["E"] is None or cols["N"] is None:
        xy = _assign_xy(df, columns, src_crs, f, path)
        if xy is not None:
            cols["E"], cols["N"] = [xy[0]], [xy[1]]
    for ours in ("time", "E", "N", "H"):
        if cols[ours] is None:
            raise InputError(
                f"no column for {ours!r}; the file has {list(df.columns)}; give "
                f"columns={{{ours!r}: '<file column>'}} (project.toml: "
                f'[validation] columns = {{ {ours} = "<file column>" }})',
                path=path,
                key=f"validation.columns.{ours}",
            )
    if len(df) == 0:
        raise InputError("the survey has no rows", path=path, key="validation.path")
    line0 = 2 if path.suffix.lower() in (".csv", ".txt", ".tsv") else 1
    raw_time = joined_text(df, cols["time"])
    time, time_reasons = parse_times(
        raw_time,
        timezone=timezone,
        time_format=time_format,
        dayfirst=dayfirst,
        path=path,
        column=" + ".join(cols["time"]),
        line0=line0,
    )
    xyz = {k: _numeric(df[cols[k][0]]) for k in ("E", "N", "H")}
    pid_col = _resolve(df, columns, "point_id", path)
    src_col = _resolve(df, columns, "source", path)
    default_source = source or path.stem
    pid = (
        df[pid_col[0]].astype(str).str.strip() if pid_col else pd.Series([default_source] * len(df))
    )
    src = df[src_col[0]].astype(str) if src_col else pd.Series([default_source] * len(df))

    reasons = {i: [r] for i, r in time_reasons.items()}
    for k in ("E", "N", "H"):
        for i in np.flatnonzero(~np.isfinite(xyz[k])):
            reasons.setdefault(int(i), []).append(
                f"non-numeric {cols[k][0]} {df[cols[k][0]].iloc[i]!r}"
            )
    keep = np.ones(len(df), dtype=bool)
    if reasons:
        keep[list(reasons)] = False
        listed = "; ".join(
            f"row {i + line0}: {', '.join(r)}" for i, r in sorted(reasons.items())[:20]
        )
        more = f" (and {len(reasons) - 20} more)" if len(reasons) > 20 else ""
        if not keep.any():
            raise InputError(
                f"no usable survey row: {listed}{more}", path=path, key="validation.path"
            )
        warnings.warn(
            f"{path}: {len(reasons)} survey rows dropped: {listed}{more}",
            SurveyRowWarning,
            stacklevel=2,
        )
    E, N, H = xyz["E"][keep] * f, xyz["N"][keep] * f, xyz["H"][keep] * f
    _check_units(E, N, H, src_crs, path, {k: v[0] for k, v in cols.items()})
    src_text = src_crs.to_string()
    out = transform_xyz(np.column_stack([E, N, H]), src_text, project_crs)
    res = pd.DataFrame(
        {
            "point_id": pid[keep].to_numpy(),
            "time": time[keep].to_numpy(),
            "E": out[:, 0],
            "N": out[:, 1],
            "H": out[:, 2],
            "source": src[keep].to_numpy(),
        }
    )
    res["time"] = pd.to_datetime(res["time"], utc=True).dt.tz_convert(timezone)
    return res.sort_values(["point_id", "time"], kind="stable").reset_index(drop=True)


def velocity_series(survey: pd.DataFrame) -> pd.DataFrame:
    """Velocities between consecutive epochs of each point ->
    DataFrame[point_id, t_start, t_end, dt_days, d3d_m, v_m_per_day] (3D step / elapsed days)."""
    rows = []
    for pid, g in survey.sort_values("time").groupby("point_id", sort=True):
        p = g[["E", "N", "H"]].to_numpy(float)
        t = g["time"]
        d = np.linalg.norm(np.diff(p, axis=0), axis=1)
        dt = np.diff(_days(t))
        rows.append(
            pd.DataFrame(
                {
                    "point_id": pid,
                    "t_start": t.iloc[:-1].to_numpy(),
                    "t_end": t.iloc[1:].to_numpy(),
                    "dt_days": dt,
                    "d3d_m": d,
                    "v_m_per_day": d / dt,
                }
            )
        )
    out = (
        pd.concat(rows, ignore_index=True)
        if rows
        else pd.DataFrame(
            columns=["point_id", "t_start", "t_end", "dt_days", "d3d_m", "v_m_per_day"]
        )
    )
    tz = survey["time"].dt.tz
    for c in ("t_start", "t_end"):
        out[c] = pd.to_datetime(out[c], utc=True).dt.tz_convert(tz)
    return out


def fit_line(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """3D line by SVD: points (n,3) -> (centroid (3,), unit direction (3,), rms perpendicular
    distance m). For n < 2 the direction is NaN and the distance 0."""
    p = np.asarray(points, dtype=float)
    c = p.mean(axis=0)
    if len(p) < 2:
        return c, np.full(3, np.nan), 0.0
    q = p - c
    _, _, vt = np.linalg.svd(q, full_matrices=False)
    u = vt[0]
    perp = q - np.outer(q @ u, u)
    return c, u, float(np.sqrt(np.mean(np.sum(perp**2, axis=1))))


def movement_vector(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Movement of a trajectory: (last - first) projected on its SVD line -> (vector (3,) m,
    sd_line m). Points ordered in time, (n,3)."""
    p = np.asarray(points, dtype=float)
    _, u, sd = fit_line(p)
    d = p[-1] - p[0]
    if not np.all(np.isfinite(u)):
        return np.zeros(3), sd
    return (d @ u) * u, sd


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        return float("nan")
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b)))


_EPOCH = pd.Timestamp("1970-01-01", tz="UTC")


def _days(t) -> np.ndarray:
    """tz-aware times -> days since 1970-01-01 UTC (float64), whatever the resolution."""
    idx = pd.DatetimeIndex(t)
    if idx.tz is None:
        raise InputError(
            "times must be timezone-aware; expected e.g. 2022-06-06T12:00+02:00", key="time"
        )
    return (idx.tz_convert("UTC") - _EPOCH).total_seconds().to_numpy() / SECONDS_PER_DAY


def match_epochs(
    ref: pd.DataFrame, img: pd.DataFrame, *, tolerance_days: float = 3.5, match: str = "nearest"
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pair survey epochs with image epochs of one point.

    ref, img: DataFrame[time, E, N, H]. ``"nearest"``: each survey epoch takes the nearest
    image epoch within ``tolerance_days`` (an image epoch is used once, by its closest survey
    epoch). ``"interpolate"``: image positions linearly interpolated at the survey times that
    lie within the image time span widened by ``tolerance_days`` (held constant beyond it).
    -> (ref_xyz (m,3), img_xyz (m,3), ref_days (m,), img_days (m,)).
    """
    ref = ref.sort_values("time")
    img = img.sort_values("time")
    rt, it = _days(ref["time"]), _days(img["time"])
    rx, ix = ref[["E", "N", "H"]].to_numpy(float), img[["E", "N", "H"]].to_numpy(float)
    if len(it) == 0 or len(rt) == 0:
        return np.empty((0, 3)), np.empty((0, 3)), np.empty(0), np.empty(0)
    if match == "nearest":
        j = np.abs(rt[:, None] - it[None, :]).argmin(axis=1)
        gap = np.abs(rt - it[j])
        ok = gap <= tolerance_days
        best = {}
        for i in np.flatnonzero(ok):
            if j[i] not in best or gap[i] < gap[best[j[i]]]:
                best[j[i]] = i
        ri = np.array(sorted(best.values()), dtype=int)
        ii = j[ri]
        return rx[ri], ix[ii], rt[ri], it[ii]
    if match == "interpolate":
        ok = (rt >= it.min() - tolerance_days) & (rt <= it.max() + tolerance_days)
        t = rt[ok]
        interp = np.column_stack([np.interp(t, it, ix[:, k]) for k in range(3)])
        return rx[ok], interp, t, t
    raise InputError(
        f"unknown match {match!r}; expected 'nearest' or 'interpolate'", key="validation.match"
    )


def survey_positions_at(
    survey: pd.DataFrame, times, *, max_extrapolate_days: float = 14.0
) -> pd.DataFrame:
    """Survey positions of every point at ``times`` by linear interpolation in time.

    survey: DataFrame[point_id, time, E, N, H]; times: tz-aware timestamp(s). Between two
    epochs: linear; before the first / after the last epoch: linear extrapolation along the
    nearest segment (constant for a single-epoch point) up to ``max_extrapolate_days``, NaN
    beyond. -> DataFrame[point_id, time, E, N, H, gap_days (to the nearest epoch),
    extrapolated (bool)].

    Use it to place the patch queries of a batch at the survey point's position at the
    batch's first image time: the survey epoch nearest that time can be days away, and on a
    point moving 0.5 m/day that puts the patch on other material (a bias in the image
    trajectory; see docs/method-velocities.md).
    """
    tq = _days(pd.DatetimeIndex([times] if isinstance(times, pd.Timestamp) else times))
    tz = survey["time"].dt.tz
    rows = []
    for pid, g in survey.sort_values("time").groupby("point_id", sort=True):
        t = _days(g["time"])
        p = g[["E", "N", "H"]].to_numpy(float)
        for tk in tq:
            gap = float(np.min(np.abs(t - tk)))
            extra = bool(tk < t[0] or tk > t[-1])
            if len(t) == 1:
                xyz = p[0].copy()
            elif tk <= t[0]:
                xyz = p[0] + (p[1] - p[0]) * (tk - t[0]) / (t[1] - t[0])
            elif tk >= t[-1]:
                xyz = p[-1] + (p[-1] - p[-2]) * (tk - t[-1]) / (t[-1] - t[-2])
            else:
                xyz = np.array([np.interp(tk, t, p[:, k]) for k in range(3)])
            if extra and gap > max_extrapolate_days:
                xyz = np.full(3, np.nan)
            rows.append((pid, tk, *xyz, gap, extra))
    out = pd.DataFrame(rows, columns=["point_id", "t", "E", "N", "H", "gap_days", "extrapolated"])
    out.insert(
        1,
        "time",
        (_EPOCH + pd.to_timedelta(out.pop("t"), unit="D")).dt.round("us").dt.tz_convert(tz),
    )
    return out


def visible_survey_points(survey: pd.DataFrame | None, camera, rendering, t_start) -> pd.DataFrame:
    """Survey points visible from ``camera`` at ``t_start`` (their position interpolated in
    time between survey epochs): in the image (4 px margin), in front of the camera and not
    hidden behind closer terrain of ``rendering`` (its range map, m) -> DataFrame[name, x, y]
    (reference px). Points left out are named in the log."""
    if survey is None or survey.empty:
        return pd.DataFrame(columns=["name", "x", "y"])
    pos = survey_positions_at(survey, [t_start])
    rows = []
    for pid, E, N, H in zip(pos["point_id"], pos["E"], pos["N"], pos["H"]):
        xyz = np.array([E, N, H], float)
        if not np.isfinite(xyz).all():
            log.warning(
                "survey point %s has no position near %s; not tracked in this batch", pid, t_start
            )
            continue
        px, depth = camera.project(xyz[None])
        x, y = px[0]
        if not (depth[0] > 0 and camera.in_image(px, margin=4)[0]):
            log.warning("survey point %s is outside the view; not tracked", pid)
            continue
        r = rendering.range_m[int(round(y)), int(round(x))]
        dist = float(np.linalg.norm(xyz - camera.C))
        if np.isfinite(r) and dist > r * 1.05 + 2.0:
            log.warning("survey point %s is hidden behind closer terrain; not tracked", pid)
            continue
        rows.append((str(pid), float(x), float(y)))
    return pd.DataFrame(rows, columns=["name", "x", "y"])


def survey_trajectories(tracks3d: pd.DataFrame) -> pd.DataFrame:
    """The image trajectories of the survey points: the valid ``kind == "survey"`` rows of
    tracks3d.parquet -> DataFrame[point_id (str), time, E, N, H (project CRS, m), batch], the
    input of :func:`validate`."""
    s = tracks3d[(tracks3d["kind"] == "survey") & tracks3d["valid"]]
    return pd.DataFrame(
        {
            "point_id": s["name"].astype(str),
            "time": s["time"],
            "E": s["E"],
            "N": s["N"],
            "H": s["H"],
            "batch": s["batch"],
        }
    )


def _line_at(times: np.ndarray, xyz: np.ndarray, t: float) -> np.ndarray:
    """Least-squares straight-line motion through (times days, xyz (n,3)) evaluated at t."""
    if len(times) == 1:
        return xyz[0]
    a = np.column_stack([np.ones_like(times), times - times.mean()])
    coef, *_ = np.linalg.lstsq(a, xyz, rcond=None)
    return coef[0] + coef[1] * (t - times.mean())


def chain_batches(
    trajectory: pd.DataFrame, *, bridge_points: int = 3, max_bridge_days: float = 10.0
) -> tuple[pd.DataFrame, dict]:
    """Join the per-batch image trajectories of one point into one trajectory.

    trajectory: DataFrame[time, E, N, H, batch] of one point (one row per time and batch).
    Each batch re-queries the point (at the survey position the pipeline chose for the
    batch start), so its absolute positions may belong to other material than the previous
    batch's. Batch b is shifted by (previous position - batch-b position) at the latest time
    both hold (batches overlap by one frame). Where no time is shared (the point is invalid
    at the overlap frame in one of them) the gap is bridged: straight-line motions are
    fitted to the last ``bridge_points`` positions before and the first after the gap and
    the shift is their difference at the middle of the gap (``bridged``); a batch with a
    single valid position next to a gap of more than ``max_bridge_days`` is kept unshifted
    (``unchained``). Shared times keep the earlier batch's position.
    -> (DataFrame[time, E, N, H], {"n_batches", "bridged", "unchained", "max_shift_m"}).
    """
    cols = ["E", "N", "H"]
    t = trajectory.dropna(subset=cols)
    info = {"n_batches": 0, "bridged": 0, "unchained": 0, "max_shift_m": 0.0}
    if "batch" not in t.columns or t["batch"].nunique() <= 1:
        out = t.groupby("time", sort=True)[cols].median().reset_index()
        info["n_batches"] = int(t["batch"].nunique()) if "batch" in t.columns else 1
        return out, info
    done = None
    for _batch, g in t.groupby("batch", sort=True):
        g = g.groupby("time", sort=True)[cols].median()
        info["n_batches"] += 1
        if done is None:
            done = g
            continue
        shared = done.index.intersection(g.index)
        shift = None
        if len(shared):
            ts = shared.max()
            shift = done.loc[ts].to_numpy(float) - g.loc[ts].to_numpy(float)
        else:
            before = done[done.index < g.index.min()].tail(bridge_points)
            after = g.head(bridge_points)
            if len(before) and len(after):
                tb, ta = _days(before.index), _days(after.index)
                gap = float(ta[0] - tb[-1])
                if (len(before) >= 2 and len(after) >= 2) or gap <= max_bridge_days:
                    tm = 0.5 * (ta[0] + tb[-1])
                    shift = _line_at(tb, before.to_numpy(float), tm) - _line_at(
                        ta, after.to_numpy(float), tm
                    )
                    info["bridged"] += 1
        if shift is not None:
            g = g + shift
            info["max_shift_m"] = max(info["max_shift_m"], float(np.linalg.norm(shift)))
        else:
            info["unchained"] += 1
        done = pd.concat([done, g[~g.index.isin(done.index)]]).sort_index()
    return done.reset_index(), info


def validate(
    survey: pd.DataFrame,
    image_trajectories: pd.DataFrame,
    *,
    lod_m_per_day: float,
    tolerance_days: float = 3.5,
    match: str = "nearest",
    chain: bool = True,
) -> pd.DataFrame:
    """Compare survey points with image trajectories -> validation table (+ "MAE" row).

    survey: DataFrame[point_id, time, E, N, H, source] (project CRS); image_trajectories:
    DataFrame[point_id, time, E, N, H] (rows sharing point_id and time are reduced to their
    median, so the raw 5x5 patch tracks may be passed; NaN rows ignored). Per point: matched epochs
    (:func:`match_epochs`),
    movement vectors (:func:`movement_vector`), diff_x/y/z_m = image - reference movement
    (the image movement scaled by ``span_scale`` = survey time span / image time span of the
    matched epochs, 1 for ``"interpolate"``, so both cover the same time),
    diff_total_m = |image - reference movement| (3D), diff_length_m = |image| - |reference|,
    diff_direction_deg = 3D angle between the movement vectors, centroid_offset_m = distance
    between the centroids of the matched positions (the measure that matters for points
    below the LoD: below_lod = v_ref < lod_m_per_day), v_*_m_per_day = |movement| / elapsed
    days between the first and last matched epochs. Points without >= 2 matched epochs get
    NaNs and a note. The last row (point_id "MAE") holds the mean absolute value of each
    numeric column over the points.

    When ``image_trajectories`` has a ``batch`` column and ``chain`` is True, the batches
    of a point are joined by :func:`chain_batches` (displacements chained at the shared
    frame, or bridged over a gap) before matching; ``n_batches`` / ``bridged_batches`` /
    ``unchained_batches`` / ``batch_shift_m`` say
    what was done. Without chaining, the jump between batches (the re-queried patch sits on
    the material at the survey position of the epoch nearest the batch start) biases the
    image velocity: -8 % on the sample scene.
    """
    rows = []
    # several rows per point and time (e.g. the 5x5 patch, or a frame shared by two batches)
    # -> their median position (within a batch; batches are chained)
    cols = ["E", "N", "H"]
    it = image_trajectories.dropna(subset=cols)
    by_batch = chain and "batch" in it.columns
    keys = ["point_id", "batch", "time"] if by_batch else ["point_id", "time"]
    traj = it.groupby(keys, sort=True)[cols].median().reset_index()
    img_groups, chain_info = {}, {}
    for pid, g in traj.groupby("point_id", sort=False):
        if by_batch:
            img_groups[pid], chain_info[pid] = chain_batches(g)
        else:
            img_groups[pid] = g
    for pid, ref in survey.groupby("point_id", sort=True):
        src = ", ".join(sorted(set(map(str, ref["source"])))) if "source" in ref else ""
        row = {"point_id": pid, "source": src, "n_epochs": 0, "first": pd.NaT, "last": pd.NaT}
        img = img_groups.get(pid)
        if img is None:
            img = img_groups.get(str(pid))
        if img is None:
            rows.append({**row, "note": "no image trajectory for this point"})
            continue
        ci = chain_info.get(pid, chain_info.get(str(pid)))
        if ci is not None:
            row.update(
                n_batches=ci["n_batches"],
                bridged_batches=ci["bridged"],
                unchained_batches=ci["unchained"],
                batch_shift_m=ci["max_shift_m"],
            )
        rx, ix, rt, it = match_epochs(ref, img, tolerance_days=tolerance_days, match=match)
        row["n_epochs"] = int(len(rx))
        if len(rx) < 2:
            rows.append(
                {
                    **row,
                    "note": f"fewer than 2 survey epochs within {tolerance_days} "
                    "days of an image epoch",
                }
            )
            continue
        tz = ref["time"].dt.tz
        row["first"] = (_EPOCH + pd.Timedelta(days=float(rt[0]))).round("us").tz_convert(tz)
        row["last"] = (_EPOCH + pd.Timedelta(days=float(rt[-1]))).round("us").tz_convert(tz)
        m_ref, sd_ref = movement_vector(rx)
        m_img, sd_img = movement_vector(ix)
        # nearest matching pairs epochs up to tolerance_days apart, so the two movements may
        # span different times: the image movement is scaled to the survey's time span
        span_scale = (rt[-1] - rt[0]) / (it[-1] - it[0]) if it[-1] > it[0] else np.nan
        m_img_s = m_img * span_scale if np.isfinite(span_scale) else m_img
        diff = m_img_s - m_ref
        v_ref = np.linalg.norm(m_ref) / (rt[-1] - rt[0])
        v_img = np.linalg.norm(m_img) / (it[-1] - it[0]) if it[-1] > it[0] else np.nan
        row.update(
            {
                "sd_line_ref_m": sd_ref,
                "sd_line_img_m": sd_img,
                "diff_x_m": diff[0],
                "diff_y_m": diff[1],
                "diff_z_m": diff[2],
                "diff_total_m": float(np.linalg.norm(diff)),
                "diff_direction_deg": _angle_deg(m_img, m_ref),
                "centroid_offset_m": float(np.linalg.norm(ix.mean(axis=0) - rx.mean(axis=0))),
                "v_ref_m_per_day": float(v_ref),
                "v_img_m_per_day": float(v_img),
                "diff_length_m": float(np.linalg.norm(m_img_s) - np.linalg.norm(m_ref)),
                "span_scale": float(span_scale),
                "below_lod": bool(v_ref < lod_m_per_day),
                "max_match_gap_days": float(np.max(np.abs(rt - it))),
                "note": "",
            }
        )
        rows.append(row)
    out = pd.DataFrame(rows)
    for c in VALIDATION_COLUMNS + [
        "diff_length_m",
        "span_scale",
        "below_lod",
        "max_match_gap_days",
        "note",
        "n_batches",
        "bridged_batches",
        "unchained_batches",
        "batch_shift_m",
    ]:
        if c not in out.columns:
            out[c] = np.nan
    numeric = [c for c in VALIDATION_COLUMNS[5:] + ["diff_length_m"]]
    good = out[out["n_epochs"] >= 2]
    mae = {
        c: float(np.nanmean(np.abs(good[c].astype(float)))) if len(good) else np.nan
        for c in numeric
    }
    mae.update(
        point_id="MAE",
        source="mean absolute value over points",
        n_epochs=int(good["n_epochs"].sum()) if len(good) else 0,
        first=pd.NaT,
        last=pd.NaT,
        below_lod=None,
        note=f"lod_m_per_day={lod_m_per_day:.4f}; match={match}; batches chained={bool(by_batch)}",
    )
    per_point = ("max_match_gap_days", "span_scale", "n_batches", "bridged_batches")
    mae.update(dict.fromkeys(per_point + ("unchained_batches", "batch_shift_m"), np.nan))
    out = pd.concat([out, pd.DataFrame([mae])], ignore_index=True)
    extra = [c for c in out.columns if c not in VALIDATION_COLUMNS]
    return out[VALIDATION_COLUMNS + extra]
