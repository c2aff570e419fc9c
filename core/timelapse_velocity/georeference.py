"""Back-projection: reference-frame pixels -> 3D points (E, N, H) through a rendering's XYZ map.

For each pixel position (sub-pixel, ``(x, y)`` = column, row, origin at the centre of the
top-left pixel) the XYZ map of the reference :class:`~timelapse_velocity.render.Rendering`
is sampled:

- bilinear interpolation of the 4 neighbouring pixels when all 4 hold a real point and lie
  on one surface (their ranges within ``same_surface_rel`` of each other);
- otherwise the nearest valid pixel within ``search_radius_px``.

The 3D point is reprojected with the camera; points whose reprojection error exceeds
``max_reprojection_px`` are rejected (``valid`` False, coordinates NaN).

``sigma_m`` is the expected 3D error (m) from the registration residual: an image error of
``rmse_px`` pixels at range ``r`` displaces the point laterally by ``rmse_px * r / f``
(``f`` = focal length in px), i.e. ``sigma_m = rmse_px * range_m / focal_px``.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from .camera import Camera
from .errors import InputError

COLUMNS = ["E", "N", "H", "range_m", "reproj_px", "sigma_m", "valid"]


def _bilinear(xyz: np.ndarray, rng: np.ndarray, valid: np.ndarray, x: np.ndarray,
              y: np.ndarray, same_surface_rel: float):
    """Bilinear XYZ (M, 3) and a (M,) bool where the 4 neighbours are valid and coplanar."""
    H, W = valid.shape
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < W) & (y0 + 1 < H)
    out = np.full((len(x), 3), np.nan)
    ok = np.zeros(len(x), dtype=bool)
    i = np.flatnonzero(inside)
    if len(i) == 0:
        return out, ok
    xa, ya = x0[i], y0[i]
    fx, fy = (x[i] - xa)[:, None], (y[i] - ya)[:, None]
    corners = [(ya, xa), (ya, xa + 1), (ya + 1, xa), (ya + 1, xa + 1)]
    v = np.ones(len(i), dtype=bool)
    r = []
    for cy, cx in corners:
        v &= valid[cy, cx]
        r.append(rng[cy, cx])
    r = np.stack(r, axis=1).astype(np.float64)
    with np.errstate(invalid="ignore"):
        rmin, rmax = np.nanmin(np.where(v[:, None], r, np.nan), axis=1), r.max(axis=1)
        v &= (rmax - rmin) <= same_surface_rel * rmin
    p00, p01, p10, p11 = (xyz[cy, cx] for cy, cx in corners)
    val = (p00 * (1 - fx) * (1 - fy) + p01 * fx * (1 - fy) + p10 * (1 - fx) * fy + p11 * fx * fy)
    out[i[v]] = val[v]
    ok[i[v]] = True
    return out, ok


def _nearest(xyz: np.ndarray, valid: np.ndarray, x: np.ndarray, y: np.ndarray, radius: int):
    """XYZ (M, 3) of the nearest valid pixel centre within ``radius`` px (NaN where none)."""
    H, W = valid.shape
    xc, yc = np.rint(x).astype(np.int64), np.rint(y).astype(np.int64)
    best = np.full(len(x), np.inf)
    by = np.zeros(len(x), dtype=np.int64)
    bx = np.zeros(len(x), dtype=np.int64)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            cx, cy = xc + dx, yc + dy
            inside = (cx >= 0) & (cy >= 0) & (cx < W) & (cy < H)
            cxs, cys = np.where(inside, cx, 0), np.where(inside, cy, 0)
            d2 = (cx - x) ** 2 + (cy - y) ** 2
            better = inside & valid[cys, cxs] & (d2 < best) & (d2 <= (radius + 0.5) ** 2)
            best = np.where(better, d2, best)
            by = np.where(better, cys, by)
            bx = np.where(better, cxs, bx)
    out = np.full((len(x), 3), np.nan)
    found = np.isfinite(best)
    out[found] = xyz[by[found], bx[found]]
    return out


def backproject(camera: Camera, rendering, px, *, max_reprojection_px: float = 2.0,
                rmse_px: float = 0.0, search_radius_px: int = 2,
                same_surface_rel: float = 0.03) -> pd.DataFrame:
    """Pixels -> 3D points through the rendering's XYZ map.

    camera: the registered reference camera that produced ``rendering``. px: (N, 2) float
    reference-frame pixels (x, y); NaN rows give invalid results. max_reprojection_px: reject
    points whose reprojection is farther than this from ``px``. rmse_px: the registration
    RMSE (px) used for ``sigma_m``. Returns a DataFrame with N rows (input order) and columns
    E, N, H (m, project CRS), range_m (m from the camera centre), reproj_px (px),
    sigma_m (m, = rmse_px * range_m / focal_px), valid (bool); NaN where not valid.
    """
    px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    valid_map = np.asarray(rendering.valid, dtype=bool)
    if valid_map.shape != (camera.height, camera.width):
        raise InputError(f"rendering is {valid_map.shape[1]}x{valid_map.shape[0]} px but the "
                         f"camera is {camera.width}x{camera.height} px; expected the rendering "
                         "made with this camera")
    xyz_map = rendering.xyz
    rng_map = rendering.range_m
    x, y = px[:, 0], px[:, 1]
    finite = np.isfinite(x) & np.isfinite(y)
    xs, ys = np.where(finite, x, -10.0), np.where(finite, y, -10.0)

    pts, ok = _bilinear(xyz_map, rng_map, valid_map, xs, ys, same_surface_rel)
    rest = np.flatnonzero(finite & ~ok)
    if len(rest):
        pts[rest] = _nearest(xyz_map, valid_map, xs[rest], ys[rest], int(search_radius_px))

    have = np.isfinite(pts).all(axis=1)
    reproj = np.full(len(px), np.nan)
    if have.any():
        uv, depth = camera.project(pts[have])
        err = np.hypot(uv[:, 0] - x[have], uv[:, 1] - y[have])
        err[~(depth > 0)] = np.inf
        reproj[have] = err
    with np.errstate(invalid="ignore"):
        good = have & (reproj <= max_reprojection_px)
    rng = np.linalg.norm(pts - camera.C, axis=1)
    pts[~good] = np.nan
    rng[~good] = np.nan
    sigma = float(rmse_px) * rng / camera.focal_px
    reproj = np.where(np.isfinite(reproj), reproj, np.nan)
    return pd.DataFrame({"E": pts[:, 0], "N": pts[:, 1], "H": pts[:, 2], "range_m": rng,
                         "reproj_px": reproj, "sigma_m": sigma, "valid": good})
