"""Back-projection: reference-frame pixels -> 3D points (E, N, H) through a rendering's XYZ map.

Pixels are ``(x, y)`` = (column, row), origin at the centre of the top-left pixel, in the
reference frame whose camera produced the :class:`~timelapse_velocity.render.Rendering`.
For each pixel position the 3D point is looked up in the XYZ map:

1. **Interpolation** (the usual case): the 2 x 2 pixels around the sub-pixel position are
   used when at least 3 of them hold a real point on one surface (ranges within
   ``same_surface_rel`` of the nearest one) that projects within ``max_reprojection_px`` of
   the pixel. Their points' inverse depths are fitted as an
   affine function of the undistorted image coordinates (least squares, exact for a planar
   patch, i.e. a perspective-correct bilinear interpolation) and the pixel's own ray is
   intersected with that patch. This uses the points' true projections, not their pixel
   centres, so the result has no half-pixel quantisation.
2. **Nearest** otherwise (holes, depth edges): the nearest valid pixel within
   ``search_radius_px``, its stored point returned as is (never a blend across an edge).

``reproj_px`` is the image distance between the pixel and the projection of the farthest
3D point the result rests on (for a nearest lookup: the reprojection error of the returned
point; for an interpolation: how far the surface support lies from the pixel). Results with
``reproj_px > max_reprojection_px`` are rejected (``valid`` False, coordinates NaN; the
``reproj_px`` value is kept to say why).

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
_RIDGE_PX2 = 1e-6  # regularises the slope terms when neighbours hold the same point


def _camera_frame(camera: Camera, xyz: np.ndarray) -> np.ndarray:
    """(..., 3) world points -> camera-frame coordinates (..., 3), float64."""
    return (xyz - camera.C) @ camera.R.T


def _interpolate(camera: Camera, xyz_map, rng_map, valid_map, qn, x, y, same_surface_rel,
                max_support_px):
    """Perspective-correct interpolation from the 2 x 2 neighbourhood.

    qn: (M, 2) undistorted normalised coordinates of the queries. Returns (points (M, 3),
    support distance px (M,), ok (M,) bool)."""
    H, W = valid_map.shape
    m = len(x)
    pts = np.full((m, 3), np.nan)
    support = np.full(m, np.nan)
    ok = np.zeros(m, dtype=bool)
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    inside = np.flatnonzero((x0 >= 0) & (y0 >= 0) & (x0 + 1 < W) & (y0 + 1 < H))
    if len(inside) == 0:
        return pts, support, ok
    xa, ya = x0[inside], y0[inside]
    fx, fy = x[inside] - xa, y[inside] - ya
    cy = np.stack([ya, ya, ya + 1, ya + 1], axis=1)  # (K, 4)
    cx = np.stack([xa, xa + 1, xa, xa + 1], axis=1)
    v = valid_map[cy, cx]
    r = np.where(v, rng_map[cy, cx], np.nan).astype(np.float64)
    # the reference surface: the valid neighbour nearest to the query
    d2 = np.stack([fx ** 2 + fy ** 2, (1 - fx) ** 2 + fy ** 2, fx ** 2 + (1 - fy) ** 2,
                   (1 - fx) ** 2 + (1 - fy) ** 2], axis=1)
    ref = np.argmin(np.where(v, d2, np.inf), axis=1)
    r_ref = r[np.arange(len(inside)), ref]
    with np.errstate(invalid="ignore"):
        use = v & (np.abs(r - r_ref[:, None]) <= same_surface_rel * r_ref[:, None])
    k = np.flatnonzero(use.sum(axis=1) >= 3)
    if len(k) == 0:
        return pts, support, ok
    use = use[k]
    pc = _camera_frame(camera, xyz_map[cy[k], cx[k]])  # (K, 4, 3)
    pc = np.where(use[..., None], pc, np.array([0.0, 0.0, 1.0]))  # unused: harmless
    z = pc[..., 2]
    use &= z > 0
    f = camera.focal_px
    q = qn[inside[k]]
    du = (pc[..., 0] / z - q[:, :1]) * f  # (K, 4) px (undistorted scale)
    dv = (pc[..., 1] / z - q[:, 1:]) * f
    dist = np.sqrt(du * du + dv * dv)
    use &= dist <= max_support_px  # a neighbour whose point lies elsewhere is not support
    enough = use.sum(axis=1) >= 3
    k, use, du, dv, z, dist, q = (a_[enough] for a_ in (k, use, du, dv, z, dist, q))
    use = use.astype(np.float64)
    iz = 1.0 / z
    # weighted least squares: 1/z = a + b du + c dv; a = inverse depth at the query
    s1, su, sv = use.sum(1), (use * du).sum(1), (use * dv).sum(1)
    suu = (use * du * du).sum(1) + _RIDGE_PX2
    svv = (use * dv * dv).sum(1) + _RIDGE_PX2
    suv = (use * du * dv).sum(1)
    t0, t1, t2 = (use * iz).sum(1), (use * du * iz).sum(1), (use * dv * iz).sum(1)
    M = np.stack([np.stack([s1, su, sv], -1), np.stack([su, suu, suv], -1),
                  np.stack([sv, suv, svv], -1)], -2)
    a = np.linalg.solve(M, np.stack([t0, t1, t2], -1)[..., None])[:, 0, 0]
    good = a > 0
    depth = np.where(good, 1.0 / np.where(good, a, 1.0), np.nan)
    ray_cam = np.column_stack([q, np.ones(len(q))]) * depth[:, None]
    world = ray_cam @ camera.R + camera.C
    sup = np.where(use > 0, dist, 0.0).max(axis=1)
    idx = inside[k]
    pts[idx] = world
    support[idx] = sup
    ok[idx] = good
    return pts, support, ok


def _nearest(xyz_map: np.ndarray, valid_map: np.ndarray, x: np.ndarray, y: np.ndarray,
             radius: int) -> np.ndarray:
    """XYZ (M, 3) of the nearest valid pixel centre within ``radius`` px (NaN where none)."""
    H, W = valid_map.shape
    xc, yc = np.rint(x).astype(np.int64), np.rint(y).astype(np.int64)
    best = np.full(len(x), np.inf)
    by = np.zeros(len(x), dtype=np.int64)
    bx = np.zeros(len(x), dtype=np.int64)
    lim = (radius + 0.5) ** 2
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            cx, cy = xc + dx, yc + dy
            inside = (cx >= 0) & (cy >= 0) & (cx < W) & (cy < H)
            cxs, cys = np.where(inside, cx, 0), np.where(inside, cy, 0)
            d2 = (cx - x) ** 2 + (cy - y) ** 2
            better = inside & valid_map[cys, cxs] & (d2 < best) & (d2 <= lim)
            best = np.where(better, d2, best)
            by = np.where(better, cys, by)
            bx = np.where(better, cxs, bx)
    out = np.full((len(x), 3), np.nan)
    found = np.isfinite(best)
    out[found] = xyz_map[by[found], bx[found]]
    return out


def backproject(camera: Camera, rendering, px, *, max_reprojection_px: float = 2.0,
                rmse_px: float = 0.0, search_radius_px: int = 2,
                same_surface_rel: float = 0.1, chunk: int = 1 << 16) -> pd.DataFrame:
    """Pixels -> 3D points through the rendering's XYZ map.

    camera: the registered reference camera that produced ``rendering``. px: (N, 2) float
    reference-frame pixels (x, y); NaN rows give invalid results. max_reprojection_px:
    reject results resting on 3D points that project farther than this from ``px``.
    rmse_px: the registration RMSE (px) used for ``sigma_m``. same_surface_rel: neighbours
    whose range differs more than this (relative) are another surface.

    Returns a DataFrame with N rows (input order): E, N, H (m, project CRS), range_m (m from
    the camera centre), reproj_px (px), sigma_m (m, = rmse_px * range_m / focal_px), valid
    (bool); E, N, H, range_m and sigma_m are NaN where not valid. Works in chunks of
    ``chunk`` pixels (small temporaries are much faster than large fresh allocations).
    """
    px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    valid_map = np.asarray(rendering.valid, dtype=bool)
    if valid_map.shape != (camera.height, camera.width):
        raise InputError(f"rendering is {valid_map.shape[1]}x{valid_map.shape[0]} px but the "
                         f"camera is {camera.width}x{camera.height} px; expected the rendering "
                         "made with this camera")
    pts = np.full((len(px), 3), np.nan)
    reproj = np.full(len(px), np.nan)
    for start in range(0, len(px), int(chunk)):
        sl = slice(start, start + int(chunk))
        pts[sl], reproj[sl] = _lookup(camera, rendering.xyz, rendering.range_m, valid_map,
                                      px[sl], max_reprojection_px, search_radius_px,
                                      same_surface_rel)
    with np.errstate(invalid="ignore"):
        good = np.isfinite(pts).all(axis=1) & (reproj <= max_reprojection_px)
    pts[~good] = np.nan
    rng = np.linalg.norm(pts - camera.C, axis=1)
    sigma = float(rmse_px) * rng / camera.focal_px
    return pd.DataFrame({"E": pts[:, 0], "N": pts[:, 1], "H": pts[:, 2], "range_m": rng,
                         "reproj_px": reproj, "sigma_m": sigma, "valid": good})


def _lookup(camera, xyz_map, rng_map, valid_map, px, max_reprojection_px, search_radius_px,
            same_surface_rel):
    """One chunk: (points (M, 3) NaN where none, reproj_px / support distance (M,))."""
    x, y = px[:, 0], px[:, 1]
    finite = np.isfinite(x) & np.isfinite(y)
    xs, ys = np.where(finite, x, -10.0), np.where(finite, y, -10.0)
    qn = camera.undistort_normalized(np.column_stack([xs, ys]))

    pts, reproj, ok = _interpolate(camera, xyz_map, rng_map, valid_map, qn, xs, ys,
                                   same_surface_rel, max_reprojection_px)
    rest = np.flatnonzero(finite & ~ok)
    if len(rest):
        near = _nearest(xyz_map, valid_map, xs[rest], ys[rest], int(search_radius_px))
        pts[rest] = near
        have = np.isfinite(near).all(axis=1)
        pc = _camera_frame(camera, near[have])
        with np.errstate(divide="ignore", invalid="ignore"):
            d = (pc[:, :2] / pc[:, 2:] - qn[rest[have]]) * camera.focal_px
        err = np.hypot(d[:, 0], d[:, 1])
        err[~(pc[:, 2] > 0)] = np.inf
        reproj[rest] = np.nan
        reproj[rest[have]] = err
    pts[~finite] = np.nan
    reproj[~finite] = np.nan
    return pts, reproj
