"""Image-plane outputs (runs without geometry): monthly px/day rasters in reference-frame
pixel coordinates and a px/day vector map over the reference frame.

Rasters: GeoTIFF without a CRS whose transform maps raster (col, row) to reference-frame
pixels, y down: ``x = -0.5 + cell * col``, ``y = -0.5 + cell * row`` (pixel centres at
integers, as everywhere in this package). Band 1: median px/day of the intervals that
overlap the month and start in the cell; bands 2, 3: median x / y components (px/day, y
down); band 4: number of intervals. Months are calendar months in the time zone of the data.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from affine import Affine

from .. import __version__
from ..plotting import imshow_reduced, subplots
from .figures import _save
from .rasters import month_overlap_days, write_geotiff

#: raster cell size in reference-frame pixels
CELL_PX = 16


def _medians(shape, row, col, values: np.ndarray) -> np.ndarray:
    """(len(values), H, W) cell medians of each column of ``values`` (n, k); NaN empty."""
    out = np.full((values.shape[1],) + shape, np.nan)
    if not len(row):
        return out
    cell = row * shape[1] + col
    order = np.argsort(cell, kind="stable")
    cells, start = np.unique(cell[order], return_index=True)
    for k in range(values.shape[1]):
        v = values[order, k]
        med = [np.nanmedian(g) if np.isfinite(g).any() else np.nan for g in np.split(v, start[1:])]
        out[k].flat[cells] = med
    return out


def write_pixel_rasters(
    folder, velocities: pd.DataFrame, width: int, height: int, *, cell_px: int = CELL_PX
) -> list[Path]:
    """Write ``pixel_velocity_YYYY-MM.tif`` per month touched by the intervals of
    ``velocities`` (:func:`timelapse_velocity.image_plane.pixel_velocities`) over an image of
    ``width`` x ``height`` px. Returns the paths in month order."""
    folder = Path(folder)
    v = velocities.loc[
        np.isfinite(velocities[["x_px", "y_px", "v_px_per_day"]].to_numpy(float)).all(axis=1)
    ]
    if v.empty:
        return []
    shape = (int(np.ceil(height / cell_px)), int(np.ceil(width / cell_px)))
    col = np.clip(np.floor((v["x_px"].to_numpy() + 0.5) / cell_px).astype(int), 0, shape[1] - 1)
    row = np.clip(np.floor((v["y_px"].to_numpy() + 0.5) / cell_px).astype(int), 0, shape[0] - 1)
    transform = Affine(cell_px, 0.0, -0.5, 0.0, cell_px, -0.5)
    ts, te = v["t_start"], v["t_end"]
    tz = ts.dt.tz
    months = pd.period_range(
        ts.min().tz_localize(None).to_period("M"),
        (te.max() - pd.Timedelta(microseconds=1)).tz_localize(None).to_period("M"),
        freq="M",
    )
    values = v[["v_px_per_day", "vx_px_per_day", "vy_px_per_day"]].to_numpy(float)
    desc = (
        "median velocity (px/day)",
        "median x velocity (px/day)",
        "median y velocity (px/day, down)",
        "number of intervals",
    )
    out = []
    for m in months:
        use = month_overlap_days(ts, te, m, tz) > 0
        if not use.any():
            continue
        med = _medians(shape, row[use], col[use], values[use])
        cnt = np.zeros(shape)
        np.add.at(cnt, (row[use], col[use]), 1.0)
        tags = {
            "units": "px/day",
            "month": m.strftime("%Y-%m"),
            "timezone": str(tz),
            "coordinates": f"reference-frame pixels (x right, y down), cell {cell_px} px",
            "method": "median of the per-interval image velocities that overlap the "
            "month, at the interval start pixel",
            "n_intervals": str(int(use.sum())),
            "software": f"timelapse-velocity {__version__}",
        }
        p = folder / f"pixel_velocity_{m.strftime('%Y-%m')}.tif"
        out.append(
            write_geotiff(
                p,
                np.concatenate([med, cnt[None]]).astype("float32"),
                transform,
                None,
                descriptions=desc,
                tags=tags,
            )
        )
    return out


def pixel_velocity_map(
    path, image: np.ndarray, velocities: pd.DataFrame, *, max_arrows: int = 2000
) -> Path:
    """Per-track median image velocity (px/day) as arrows coloured by speed over ``image``
    (H, W, 3) RGB, at each track's first position; arrows scaled to be visible (the
    scale is in the title)."""
    img = np.asarray(image)
    h, w = img.shape[:2]
    fig, ax = subplots(figsize=(10, 10 * h / max(w, 1)))
    imshow_reduced(ax, img, 1200, cmap="gray" if img.ndim == 2 else None)
    v = velocities.loc[np.isfinite(velocities["v_px_per_day"].to_numpy(float))]
    scale = 1.0
    if len(v):
        g = (
            v.groupby("track_id")
            .agg(
                x=("x_px", "first"),
                y=("y_px", "first"),
                vx=("vx_px_per_day", "median"),
                vy=("vy_px_per_day", "median"),
                s=("v_px_per_day", "median"),
            )
            .iloc[:max_arrows]
        )
        top = float(np.nanpercentile(g["s"], 95)) if len(g) else 0.0
        scale = 30.0 / top if top > 0 else 1.0  # the p95 speed draws 30 px long
        q = ax.quiver(
            g["x"],
            g["y"],
            g["vx"] * scale,
            g["vy"] * scale,
            g["s"],
            angles="xy",
            scale_units="xy",
            scale=1,
            cmap="viridis",
            width=0.002,
        )
        fig.colorbar(q, ax=ax, label="median image velocity (px/day)", shrink=0.6)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_axis_off()
    ax.set_title(f"image velocity per track (px/day; arrows x{scale:.3g} days)")
    return _save(fig, path)
