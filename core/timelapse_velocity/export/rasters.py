"""Monthly mean velocity rasters (Cloud-Optimised GeoTIFF).

Each velocity row (one track, one interval [t_start, t_end]) falls in the grid cell of its
start position (E, N, project CRS). For a calendar month M the cell value is the
time-weighted mean

    v_M = sum_i w_i v_i / sum_i w_i,   w_i = overlap of [t_start_i, t_end_i] with M (days),

so an interval with 10 days in June and 4 in July counts 10 in June and 4 in July. The
whole-period raster (``velocity_mean.tif``) weights every row by its full duration.
Band 1: mean 3D velocity (m/day, float32, NaN nodata); band 2: number of intervals that
touched the cell in that period. Months are calendar months in the time zone of the data
(the first ``t_start``'s zone; UTC if naive). Outlier rows are left out.
The grid is aligned to multiples of ``resolution_m`` and shared by all months.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from affine import Affine

from .. import __version__
from ..errors import InputError, require_columns
from ..io_utils import atomic_path
from .gpkg import check_crs

DEFAULT_METHOD = (
    "time-weighted mean of per-interval 3D velocities at the interval start "
    "position; weight = overlap of the interval with the period (days)"
)


def _cog_available() -> bool:
    import rasterio

    with rasterio.Env() as env:
        return "COG" in env.drivers()


def write_geotiff(
    path, bands: np.ndarray, transform, crs: str, *, descriptions, tags: dict, nodata=np.nan
) -> Path:
    """Write ``bands`` (B, H, W) float32 as a Cloud-Optimised GeoTIFF, atomically.

    Uses GDAL's COG driver when rasterio's GDAL has it (LAYOUT=COG, overviews, DEFLATE),
    else a tiled GTiff with overviews copied ahead of the data (COPY_SRC_OVERVIEWS).
    """
    import rasterio
    import rasterio.shutil
    from rasterio.enums import Resampling

    path = Path(path)
    bands = np.asarray(bands, dtype="float32")
    b, h, w = bands.shape
    grid = dict(
        width=w,
        height=h,
        count=b,
        dtype="float32",
        crs=crs,
        transform=transform,
        nodata=nodata,
        compress="DEFLATE",
    )
    with atomic_path(path) as tmp:
        if _cog_available():
            profile = dict(
                driver="COG",
                **grid,
                predictor=3,
                blocksize=256,
                overview_resampling="average",
                BIGTIFF="IF_SAFER",
            )
            with rasterio.open(tmp, "w", **profile) as dst:
                dst.write(bands)
                for i, d in enumerate(descriptions, start=1):
                    dst.set_band_description(i, d)
                dst.update_tags(**tags)
        else:  # pragma: no cover - old GDAL without the COG driver
            mem = tmp.with_suffix(".tmp.tif")
            prof = dict(driver="GTiff", **grid, tiled=True, blockxsize=256, blockysize=256)
            with rasterio.open(mem, "w", **prof) as dst:
                dst.write(bands)
                for i, d in enumerate(descriptions, start=1):
                    dst.set_band_description(i, d)
                dst.update_tags(**tags)
                factors = [f for f in (2, 4, 8, 16) if min(h, w) // f >= 1]
                if factors:
                    dst.build_overviews(factors, Resampling.average)
            with rasterio.open(mem) as src:
                rasterio.shutil.copy(
                    src,
                    tmp,
                    driver="GTiff",
                    tiled=True,
                    blockxsize=256,
                    blockysize=256,
                    compress="DEFLATE",
                    COPY_SRC_OVERVIEWS="YES",
                )
            mem.unlink()
    return path


def grid_for(e: np.ndarray, n: np.ndarray, resolution_m: float):
    """Aligned grid covering points (E, N): returns (transform, height, width, col, row).

    Cell edges are multiples of ``resolution_m``; cell (k, l) holds ``k r <= E < (k+1) r``
    and ``l r <= N < (l+1) r`` (a point on an edge goes to the cell east / north of it).
    """
    r = float(resolution_m)
    ke, kn = np.floor(e / r).astype(np.int64), np.floor(n / r).astype(np.int64)
    col = (ke - ke.min()).astype(int)
    row = (kn.max() - kn).astype(int)
    width, height = int(col.max()) + 1, int(row.max()) + 1
    transform = Affine(r, 0.0, float(ke.min()) * r, 0.0, -r, float(kn.max() + 1) * r)
    return transform, height, width, col, row


def month_overlap_days(t_start: pd.Series, t_end: pd.Series, month: pd.Period, tz) -> np.ndarray:
    """Days of each interval [t_start, t_end] inside calendar ``month`` (in zone ``tz``)."""
    m0 = pd.Timestamp(month.start_time).tz_localize(tz)
    m1 = pd.Timestamp((month + 1).start_time).tz_localize(tz)
    a = t_start.where(t_start > m0, m0)
    b = t_end.where(t_end < m1, m1)
    return np.clip(((b - a) / pd.Timedelta(days=1)).to_numpy(float), 0.0, None)


def _accumulate(shape, row, col, v, w):
    """Weighted mean and count per cell; cells without weight get NaN / 0."""
    num = np.zeros(shape)
    den = np.zeros(shape)
    cnt = np.zeros(shape)
    use = (w > 0) & np.isfinite(v)
    np.add.at(num, (row[use], col[use]), w[use] * v[use])
    np.add.at(den, (row[use], col[use]), w[use])
    np.add.at(cnt, (row[use], col[use]), 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(den > 0, num / den, np.nan)
    return mean, cnt


def _fill_gaps(mean: np.ndarray, max_distance_m: float, resolution_m: float, mask=None):
    """Inverse-distance fill of NaN cells within ``max_distance_m`` (rasterio.fill)."""
    from rasterio.fill import fillnodata

    valid = np.isfinite(mean)
    if not valid.any() or valid.all():
        return mean
    dist_px = max(1, int(round(max_distance_m / resolution_m)))
    filled = fillnodata(
        np.where(valid, mean, 0.0).astype("float32"),
        mask=valid.astype("uint8"),
        max_search_distance=dist_px,
        smoothing_iterations=0,
    )
    out = np.where(valid, mean, filled).astype(float)
    # fillnodata leaves unreachable cells at the input value (0): keep those NaN
    reach = (
        fillnodata(
            valid.astype("float32"),
            mask=valid.astype("uint8"),
            max_search_distance=dist_px,
            smoothing_iterations=0,
        )
        > 0.5
    )
    out[~reach] = np.nan
    if mask is not None:
        out[~mask & ~valid] = np.nan
    return out


def _zones_mask(zones, transform, shape, crs):
    from rasterio.features import geometry_mask

    z = zones if zones.crs is not None else zones.set_crs(crs)
    z = z.to_crs(crs)
    return geometry_mask(list(z.geometry), out_shape=shape, transform=transform, invert=True)


def write_monthly_rasters(
    folder,
    velocities: pd.DataFrame,
    *,
    resolution_m: float = 2.0,
    crs: str = "EPSG:2056",
    zones=None,
    gap_fill_m: float | None = None,
    method_note: str = "",
) -> list[Path]:
    """Write ``velocity_YYYY-MM.tif`` per month touched by the intervals + ``velocity_mean.tif``.

    ``velocities``: DESIGN's velocity frame (E, N start position in ``crs``; t_start, t_end
    tz-aware; v3d_m_per_day; optional ``outlier``). ``zones``: optional polygons; cells
    whose centre is outside every zone are NaN. ``gap_fill_m``: fill empty cells from
    neighbours up to this distance (m); off by default (count band stays 0 there).
    Returns the written paths (months in order, then the mean).
    """
    folder = Path(folder)
    check_crs(crs, folder)
    need = ("E", "N", "t_start", "t_end", "v3d_m_per_day")
    require_columns(velocities, need, "velocities")
    if not resolution_m or resolution_m <= 0:
        raise InputError(
            f"expected a positive raster resolution, got {resolution_m!r}",
            key="export.raster_resolution_m",
        )
    v = velocities
    if "outlier" in v.columns:
        v = v.loc[~v["outlier"].fillna(False).astype(bool)]
    v = v.loc[np.isfinite(v[["E", "N", "v3d_m_per_day"]].to_numpy(float)).all(axis=1)]
    if v.empty:
        return []
    ts, te = pd.to_datetime(v["t_start"]), pd.to_datetime(v["t_end"])
    tz = ts.dt.tz or "UTC"
    if ts.dt.tz is None:
        ts, te = ts.dt.tz_localize("UTC"), te.dt.tz_localize("UTC")
    ts, te = ts.dt.tz_convert(tz), te.dt.tz_convert(tz)
    e, n = v["E"].to_numpy(float), v["N"].to_numpy(float)
    vel = v["v3d_m_per_day"].to_numpy(float)
    transform, h, w, col, row = grid_for(e, n, resolution_m)
    zmask = _zones_mask(zones, transform, (h, w), crs) if zones is not None else None

    months = pd.period_range(
        ts.min().tz_localize(None).to_period("M"),
        (te.max() - pd.Timedelta(microseconds=1)).tz_localize(None).to_period("M"),
        freq="M",
    )
    method = DEFAULT_METHOD + (f"; {method_note}" if method_note else "")
    if gap_fill_m:
        method += f"; gaps filled within {gap_fill_m:g} m (inverse distance)"
    base_tags = {
        "units": "m/day",
        "method": method,
        "crs": crs,
        "resolution_m": f"{resolution_m:g}",
        "software": f"timelapse-velocity {__version__}",
    }
    desc = ("mean 3D velocity (m/day)", "number of intervals")

    def finish(mean, cnt):
        if gap_fill_m:
            mean = _fill_gaps(mean, gap_fill_m, resolution_m, zmask)
        if zmask is not None:
            mean = np.where(zmask, mean, np.nan)
            cnt = np.where(zmask, cnt, 0)
        return np.stack([mean, cnt]).astype("float32")

    out: list[Path] = []
    for m in months:
        wgt = month_overlap_days(ts, te, m, tz)
        if not (wgt > 0).any():
            continue
        mean, cnt = _accumulate((h, w), row, col, vel, wgt)
        p = folder / f"velocity_{m.strftime('%Y-%m')}.tif"
        tags = {
            **base_tags,
            "month": m.strftime("%Y-%m"),
            "timezone": str(tz),
            "n_intervals": str(int((wgt > 0).sum())),
        }
        out.append(
            write_geotiff(p, finish(mean, cnt), transform, crs, descriptions=desc, tags=tags)
        )
    dur = ((te - ts) / pd.Timedelta(days=1)).to_numpy(float)
    mean, cnt = _accumulate((h, w), row, col, vel, dur)
    tags = {
        **base_tags,
        "period": f"{ts.min().isoformat()}/{te.max().isoformat()}",
        "n_intervals": str(int((dur > 0).sum())),
    }
    out.append(
        write_geotiff(
            folder / "velocity_mean.tif",
            finish(mean, cnt),
            transform,
            crs,
            descriptions=desc,
            tags=tags,
        )
    )
    return out
