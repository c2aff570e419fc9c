"""Back-projection: reference-frame pixels -> 3D points (E, N, H) through a rendering's XYZ map.

Pixels are ``(x, y)`` = (column, row), origin at the centre of the top-left pixel, in the
reference frame whose camera produced the :class:`~timelapse_velocity.render.Rendering`.
For each pixel position the 3D point is looked up in the XYZ map:

1. **Interpolation** (the usual case): the 2 x 2 pixels around the sub-pixel position are
   used when at least 3 of them hold a real point on one surface (depths within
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
(``f`` = focal length in px), i.e. ``sigma_m = rmse_px * range_m / focal_px`` (the paper's
theoretical accuracy). :func:`backproject_tracks` adds each position's tracking precision
(``match_sigma_px``, per axis) and the surface's obliquity:
``sigma_m = sqrt(rmse_px^2 + 2 match_sigma_px^2) * footprint_m_per_px`` with the footprint
the surface displacement per image pixel (:func:`footprint_m_per_px`; ``range / f`` on a
surface facing the camera, more where the line of sight grazes it); a NaN precision (a
tracker that gives none) counts as 0.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pandas as pd

from ._georef_kernels import _interpolate_kernel, _nearest_kernel, undistort_fixed_point
from .camera import Camera
from .errors import InputError

COLUMNS = ["E", "N", "H", "range_m", "reproj_px", "sigma_m", "valid"]
#: the footprint is capped at this many times range / f (a line of sight within ~6 deg of
#: the surface)
MAX_OBLIQUITY = 10.0


def _camera_frame(camera: Camera, xyz: np.ndarray) -> np.ndarray:
    """(M, 3) world points -> camera-frame coordinates (M, 3), float64 (column-wise)."""
    d = [xyz[:, i] - camera.C[i] for i in range(3)]
    R = camera.R
    return np.column_stack([R[j, 0] * d[0] + R[j, 1] * d[1] + R[j, 2] * d[2] for j in range(3)])


def _view_maps(camera: Camera, rendering, valid_map: np.ndarray):
    """(H*W, 5) per-pixel map: the stored point's undistorted normalised x, y and inverse
    depth (1/m), NaN where not valid, then the undistorted normalised x, y of the pixel
    centre itself (everywhere; bilinear interpolation of these gives a query's ray to
    ~1e-4 px, with no per-query lens inversion); interleaved so one gather fetches all.
    Cached on the rendering per camera (do not modify a rendering's arrays in place)."""
    key = (camera.R.tobytes(), camera.C.tobytes(), camera.K.tobytes(), camera.dist.tobytes())
    cached = getattr(rendering, "_view_maps_cache", None)
    if cached is not None and cached[0] == key:
        return cached[1]
    n = valid_map.size
    flat = np.flatnonzero(valid_map.ravel())
    pc = _camera_frame(camera, rendering.xyz.reshape(-1, 3)[flat])
    maps = np.full((n, 5), np.nan)
    H, W = valid_map.shape
    yy, xx = np.divmod(np.arange(n), W)
    maps[:, 3:5] = _undistort(camera, np.column_stack([xx, yy]).astype(np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = np.where(pc[:, 2] > 0, 1.0 / pc[:, 2], np.nan)
        maps[flat, 0] = pc[:, 0] * iz
        maps[flat, 1] = pc[:, 1] * iz
        maps[flat, 2] = iz
    try:
        rendering._view_maps_cache = (key, maps)
    except AttributeError:  # a frozen / slotted stand-in: just do not cache
        pass
    return maps


def _interpolate(camera: Camera, maps, shape, x, y, same_surface_rel, max_support_px):
    """Perspective-correct interpolation from the 2 x 2 neighbourhood.

    maps: from :func:`_view_maps`. x, y: (M,) finite query pixels. Returns (points (M, 3),
    support distance px (M,), ok (M,) bool)."""
    H, W = shape
    return _interpolate_kernel(
        maps,
        H,
        W,
        np.ascontiguousarray(x, np.float64),
        np.ascontiguousarray(y, np.float64),
        float(camera.focal_px),
        np.ascontiguousarray(camera.R, np.float64),
        np.ascontiguousarray(camera.C, np.float64),
        float(same_surface_rel),
        float(max_support_px) ** 2,
    )


def _undistort(camera: Camera, px: np.ndarray, iterations: int = 12) -> np.ndarray:
    """Pixels (M, 2) -> undistorted normalised coordinates (M, 2): fixed-point iteration
    x = (x_d - tangential(x)) / radial(x) (one distortion evaluation per step instead of the
    five of a finite-difference Newton step; contracts by ~3 |k1| r^2 per step, < 1e-9 after
    12 steps for webcam lenses), falling back to Camera.undistort_normalized where it did not
    converge to 1e-10."""
    K = camera.K
    yd = (px[:, 1] - K[1, 2]) / K[1, 1]
    xd = (px[:, 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    if not np.any(camera.dist):
        return np.column_stack([xd, yd])
    x, y = np.empty_like(xd), np.empty_like(yd)
    undistort_fixed_point(xd, yd, np.asarray(camera.dist, np.float64), int(iterations), x, y)
    ex, ey = camera.distort_normalized(x, y)
    with np.errstate(invalid="ignore"):
        bad = ~(np.abs(ex - xd) + np.abs(ey - yd) < 1e-10)
    out = np.column_stack([x, y])
    if bad.any():
        out[bad] = camera.undistort_normalized(px[bad])
    return out


def _near_valid(rendering, valid_map: np.ndarray, radius: int) -> np.ndarray:
    """(H, W) bool: a valid pixel lies within ``radius`` px (chessboard); cached."""
    cached = getattr(rendering, "_near_valid_cache", None)
    if cached is not None and cached[0] == radius and cached[1].shape == valid_map.shape:
        return cached[1]
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    near = cv2.dilate(valid_map.astype(np.uint8), k) > 0
    try:
        rendering._near_valid_cache = (radius, near)
    except AttributeError:
        pass
    return near


def _nearest(
    xyz_map: np.ndarray, valid_map: np.ndarray, x: np.ndarray, y: np.ndarray, radius: int
) -> np.ndarray:
    """XYZ (M, 3) of the nearest valid pixel centre within ``radius`` px (NaN where none;
    ties: the first in row-major order of the offsets)."""
    return _nearest_kernel(
        np.ascontiguousarray(xyz_map, np.float64),
        valid_map,
        np.ascontiguousarray(x, np.float64),
        np.ascontiguousarray(y, np.float64),
        int(radius),
    )


def backproject(
    camera: Camera,
    rendering,
    px,
    *,
    max_reprojection_px: float = 2.0,
    rmse_px: float = 0.0,
    search_radius_px: int = 2,
    same_surface_rel: float = 0.1,
    chunk: int = 1 << 15,
) -> pd.DataFrame:
    """Pixels -> 3D points through the rendering's XYZ map.

    camera: the registered reference camera that produced ``rendering``. px: (N, 2) float
    reference-frame pixels (x, y); NaN rows give invalid results. max_reprojection_px:
    reject results resting on 3D points that project farther than this from ``px``.
    rmse_px: the registration RMSE (px) used for ``sigma_m``. same_surface_rel: neighbours
    whose depth differs more than this (relative) are another surface.

    Returns a DataFrame with N rows (input order): E, N, H (m, project CRS), range_m (m from
    the camera centre), reproj_px (px), sigma_m (m, = rmse_px * range_m / focal_px), valid
    (bool); E, N, H, range_m and sigma_m are NaN where not valid. Works in chunks of
    ``chunk`` pixels (small temporaries are much faster than large fresh allocations).
    """
    px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    valid_map = np.asarray(rendering.valid, dtype=bool)
    if valid_map.shape != (camera.height, camera.width):
        raise InputError(
            f"rendering is {valid_map.shape[1]}x{valid_map.shape[0]} px but the "
            f"camera is {camera.width}x{camera.height} px; expected the rendering "
            "made with this camera"
        )
    maps = _view_maps(camera, rendering, valid_map)
    near_valid = _near_valid(rendering, valid_map, int(search_radius_px))
    pts = np.full((len(px), 3), np.nan)
    reproj = np.full(len(px), np.nan)

    def one(start):
        sl = slice(start, start + int(chunk))
        pts[sl], reproj[sl] = _lookup(
            camera,
            maps,
            rendering.xyz,
            valid_map,
            near_valid,
            px[sl],
            max_reprojection_px,
            search_radius_px,
            same_surface_rel,
        )

    starts = range(0, len(px), int(chunk))
    workers = min(len(starts), os.cpu_count() or 1, 8)
    if workers > 1:  # numpy releases the GIL in the array operations: chunks in threads
        with ThreadPoolExecutor(max_workers=workers) as pool:
            list(pool.map(one, starts))
    else:
        for start in starts:
            one(start)
    with np.errstate(invalid="ignore"):
        good = np.isfinite(pts).all(axis=1) & (reproj <= max_reprojection_px)
    pts[~good] = np.nan
    rng = np.linalg.norm(pts - camera.C, axis=1)
    sigma = float(rmse_px) * rng / camera.focal_px
    return pd.DataFrame(
        {
            "E": pts[:, 0],
            "N": pts[:, 1],
            "H": pts[:, 2],
            "range_m": rng,
            "reproj_px": reproj,
            "sigma_m": sigma,
            "valid": good,
        }
    )


def footprint_m_per_px(camera: Camera, rendering, px, **lookup) -> np.ndarray:
    """Surface displacement per image pixel (N,) m/px at pixels ``px`` (N, 2): the RMS over
    the image's two axes of the back-projected points' central differences 1 px apart
    (:func:`backproject`, ``lookup`` its keyword options); ``range / f`` where a neighbour
    is not back-projected (edges, holes), at most :data:`MAX_OBLIQUITY` times that."""
    px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    steps = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0], [0.0, 0.0]])
    pts = backproject(camera, rendering, np.concatenate([px + d for d in steps]), **lookup)
    xyz = pts[["E", "N", "H"]].to_numpy(float).reshape(5, len(px), 3)
    gx = np.linalg.norm(xyz[0] - xyz[1], axis=1) / 2.0
    gy = np.linalg.norm(xyz[2] - xyz[3], axis=1) / 2.0
    fp = np.sqrt((gx * gx + gy * gy) / 2.0)
    facing = pts["range_m"].to_numpy(float).reshape(5, len(px))[4] / camera.focal_px
    with np.errstate(invalid="ignore"):
        return np.where(np.isfinite(fp), np.minimum(fp, MAX_OBLIQUITY * facing), facing)


def backproject_tracks(
    tracks: pd.DataFrame,
    camera: Camera,
    rendering,
    *,
    max_reprojection_px: float = 2.0,
    rmse_px: float = 0.0,
) -> pd.DataFrame:
    """A track table in 3D: ``tracks`` (columns x, y reference-frame px and valid, e.g.
    tracks.parquet or :func:`timelapse_velocity.sequence_tracking.track_sequence`) ->
    the same rows + E, N, H, range_m, reproj_px, sigma_m (:func:`backproject`; NaN where
    not back-projected); ``valid`` becomes the tracks' valid and back-projected. With a
    ``match_sigma_px`` column (the tracker's per-axis precision, px) and ``track_id``,
    ``sigma_m`` combines it with ``rmse_px`` over each track's footprint (module doc; the
    footprint taken at the track's first back-projected position)."""
    xy = tracks[["x", "y"]].to_numpy(float)
    good = np.isfinite(xy).all(axis=1)
    bp = pd.DataFrame(
        index=tracks.index, columns=["E", "N", "H", "range_m", "reproj_px", "sigma_m"], dtype=float
    )
    bp_valid = np.zeros(len(tracks), bool)
    if good.any():
        r = backproject(
            camera, rendering, xy[good], max_reprojection_px=max_reprojection_px, rmse_px=rmse_px
        )
        for c in bp.columns:
            bp.loc[good, c] = r[c].to_numpy()
        bp_valid[good] = r["valid"].to_numpy(bool)
    if "match_sigma_px" in tracks.columns and "track_id" in tracks.columns and bp_valid.any():
        bp["sigma_m"] = _tracking_sigma_m(
            tracks, xy, bp_valid, camera, rendering, rmse_px, max_reprojection_px
        )
    t3 = pd.concat([tracks, bp], axis=1)
    t3["valid"] = tracks["valid"].to_numpy() & bp_valid
    return t3


def _tracking_sigma_m(tracks, xy, bp_valid, camera, rendering, rmse_px, max_reprojection_px):
    """(rows,) sigma_m of :func:`backproject_tracks` with the tracking precision: one
    footprint per track (its first back-projected row), NaN where not back-projected."""
    ids = tracks["track_id"].to_numpy()
    rows = np.flatnonzero(bp_valid)
    uniq, first = np.unique(ids[rows], return_index=True)
    fp_track = footprint_m_per_px(
        camera, rendering, xy[rows[first]], max_reprojection_px=max_reprojection_px
    )
    fp = np.full(len(tracks), np.nan)
    fp[rows] = fp_track[np.searchsorted(uniq, ids[rows])]
    match = tracks["match_sigma_px"].to_numpy(float)
    match = np.where(np.isfinite(match), match, 0.0)
    return np.sqrt(float(rmse_px) ** 2 + 2.0 * match**2) * fp


def _lookup(
    camera,
    maps,
    xyz_map,
    valid_map,
    near_valid,
    px,
    max_reprojection_px,
    search_radius_px,
    same_surface_rel,
):
    """One chunk: (points (M, 3) NaN where none, reproj_px / support distance (M,))."""
    x, y = px[:, 0], px[:, 1]
    finite = np.isfinite(x) & np.isfinite(y)
    xs, ys = np.where(finite, x, -10.0), np.where(finite, y, -10.0)
    pts, reproj, ok = _interpolate(
        camera, maps, valid_map.shape, xs, ys, same_surface_rel, max_reprojection_px
    )
    rest = np.flatnonzero(finite & ~ok)
    if len(rest):  # only where a valid pixel lies within the search radius (not the sky)
        H, W = valid_map.shape
        rc = np.clip(np.rint(ys[rest]).astype(np.int64), 0, H - 1)
        cc = np.clip(np.rint(xs[rest]).astype(np.int64), 0, W - 1)
        rest = rest[near_valid[rc, cc]]
    if len(rest):
        near = _nearest(xyz_map, valid_map, xs[rest], ys[rest], int(search_radius_px))
        pts[rest] = near
        have = np.isfinite(near).all(axis=1)
        qn = _undistort(camera, np.column_stack([xs[rest], ys[rest]]))
        pc = _camera_frame(camera, near[have])
        with np.errstate(divide="ignore", invalid="ignore"):
            d = (pc[:, :2] / pc[:, 2:] - qn[have]) * camera.focal_px
        err = np.hypot(d[:, 0], d[:, 1])
        err[~(pc[:, 2] > 0)] = np.inf
        reproj[rest] = np.nan
        reproj[rest[have]] = err
    pts[~finite] = np.nan
    reproj[~finite] = np.nan
    return pts, reproj
