"""Render a coloured PointCloud as seen by a Camera: synthetic image + per-pixel XYZ map.

Steps (float32 after shifting to the camera centre as local origin; the per-point and
per-pixel loops compiled in ``_render_kernels``):
projection with the camera's distortion, frustum culling, range-dependent square point
footprints (``ceil(spacing * f / depth)`` px), a two-pass z-buffer (nearest depth per pixel; then,
among the points within ``surface_tol`` of it, the one closest to the pixel centre),
occlusion clean-up (drop points seen through gaps of closer surfaces), optionally an
interpolated surface between points whose footprints are large (a near foreground;
``RenderOptions.interpolate_px``), and radiometric gap filling of empty pixels inside the
surface (sky, i.e. pixels far from any geometry, stays black and empty).
"""

from __future__ import annotations

import io
import math
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from ._render_kernels import (
    fill_maps,
    kept_depths,
    nearest_centres,
    nearest_depths,
    project_points,
)
from .camera import Camera
from .errors import InputError
from .io_utils import atomic_path
from .pointcloud import PointCloud

_EMPTY_KEY = np.iinfo(np.int64).max


@dataclass
class Rendering:
    """The rendering of a point cloud by a camera (H, W = camera.height, camera.width).

    image: (H, W, 3) uint8 RGB (gap-filled where ``filled``). xyz: (H, W, 3) float64 E, N, H
    (m, project CRS) of the visible point, NaN where not ``valid``. range_m: (H, W) float32
    distance camera centre -> point (m), NaN where not ``valid``. valid: (H, W) bool, the pixel
    holds a real point (after occlusion clean-up). filled: (H, W) bool, colour interpolated
    from neighbours (no geometry). point_index: (H, W) int64 index into the cloud, -1 empty.
    """

    image: np.ndarray
    xyz: np.ndarray
    range_m: np.ndarray
    valid: np.ndarray
    filled: np.ndarray | None = None
    point_index: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.valid.shape

    def save_npz(self, path) -> None:
        """Write the rendering to an .npz atomically.

        Per-pixel values (xyz, range_m, point_index) are stored only for ``valid`` pixels
        (packed, uncompressed: float64 coordinates barely compress and zlib is slow);
        image and masks are deflate-compressed (level 1). :meth:`load_npz` restores the full
        maps.
        """
        flat = self.valid.ravel()
        arrays = {
            "image": self.image,
            "valid": self.valid,
            "xyz_valid": self.xyz.reshape(-1, 3)[flat],
            "range_valid": self.range_m.ravel()[flat],
        }
        if self.filled is not None:
            arrays["filled"] = self.filled
        if self.point_index is not None:
            arrays["point_index_valid"] = self.point_index.ravel()[flat]
        with atomic_path(path, suffix=".npz") as tmp:
            with zipfile.ZipFile(tmp, "w", allowZip64=True) as zf:
                for name, arr in arrays.items():
                    info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
                    arr = np.ascontiguousarray(arr)
                    if arr.dtype in (np.uint8, np.bool_):  # deflate, level 1 (3x faster)
                        info.compress_type = zipfile.ZIP_DEFLATED
                        buf = io.BytesIO()
                        np.lib.format.write_array(buf, arr, allow_pickle=False)
                        zf.writestr(info, buf.getvalue(), compresslevel=1)
                        continue
                    info.compress_type = zipfile.ZIP_STORED
                    with zf.open(info, "w", force_zip64=True) as fh:
                        np.lib.format.write_array(fh, arr, allow_pickle=False)

    @classmethod
    def load_npz(cls, path) -> Rendering:
        """Read a rendering written by :meth:`save_npz` (no pickles)."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                d = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError) as exc:
            raise InputError(f"cannot read rendering ({exc})", path=path) from None
        if {"xyz", "range_m"} <= set(d):  # full maps (older files)
            return cls(
                d["image"],
                d["xyz"],
                d["range_m"],
                d["valid"].astype(bool),
                d.get("filled"),
                d.get("point_index"),
            )
        missing = {"image", "valid", "xyz_valid", "range_valid"} - set(d)
        if missing:
            raise InputError(
                f"rendering file lacks arrays {sorted(missing)}; expected a file "
                "written by Rendering.save_npz",
                path=path,
            )
        valid = d["valid"].astype(bool)
        h, w = valid.shape
        flat = valid.ravel()
        if len(d["xyz_valid"]) != int(flat.sum()):
            raise InputError(
                "rendering file is inconsistent (xyz count != valid pixels)", path=path
            )
        xyz = np.full((h * w, 3), np.nan)
        xyz[flat] = d["xyz_valid"]
        rng = np.full(h * w, np.nan, dtype=np.float32)
        rng[flat] = d["range_valid"]
        pidx = None
        if "point_index_valid" in d:
            pidx = np.full(h * w, -1, dtype=np.int64)
            pidx[flat] = d["point_index_valid"]
            pidx = pidx.reshape(h, w)
        return cls(
            d["image"], xyz.reshape(h, w, 3), rng.reshape(h, w), valid, d.get("filled"), pidx
        )


def _normalised_limits(camera: Camera, margin_px: float) -> tuple[float, ...]:
    """Undistorted normalised bounds (xmin, xmax, ymin, ymax) of the image + margin, and the
    r^2 beyond which points are culled (1.3 x that of the image border, with distortion) so
    that the fold-back of the distortion polynomial cannot wrap far-off points into view."""
    w, h = camera.width, camera.height
    xs = np.linspace(-0.5 - margin_px, w - 0.5 + margin_px, 17)
    ys = np.linspace(-0.5 - margin_px, h - 0.5 + margin_px, 13)
    border = np.concatenate(
        [
            np.column_stack([xs, np.full_like(xs, ys[0])]),
            np.column_stack([xs, np.full_like(xs, ys[-1])]),
            np.column_stack([np.full_like(ys, xs[0]), ys]),
            np.column_stack([np.full_like(ys, xs[-1]), ys]),
        ]
    )
    n = camera.undistort_normalized(border)
    fold2 = camera.fold_radius() ** 2
    if math.isfinite(fold2):  # border pixels the lens model cannot reach: up to the fold
        d = camera.distort_normalized(n[:, 0], n[:, 1])
        reached = np.hypot(*(np.column_stack(d) - camera.distorted_normalized(border)).T) < 1e-6
        reached &= (n**2).sum(axis=1) <= fold2
        far = np.sqrt(fold2) * n / np.linalg.norm(n, axis=1, keepdims=True).clip(1e-12)
        n = np.where(reached[:, None], n, far)
    pad = 0.02 * (np.abs(n).max() + 1e-9) if np.any(camera.dist) else 0.0
    r2max = float(((n**2).sum(axis=1)).max()) * (1.3 if np.any(camera.dist) else np.inf)
    r2max = min(r2max, fold2)
    return (
        float(n[:, 0].min() - pad),
        float(n[:, 0].max() + pad),
        float(n[:, 1].min() - pad),
        float(n[:, 1].max() + pad),
        r2max,
    )


def _project_chunk(xyz: np.ndarray, camera: Camera, R32: np.ndarray, lims, near: float):
    """World points (M, 3) float64 -> (index into the chunk, u, v, depth) of points in view.

    u, v: distorted pixel coordinates (float32); depth: along the optical axis (m), float32
    after the shift to the camera centre in float64 (``_render_kernels.project_points``)."""
    m = len(xyz)
    idx = np.empty(m, np.int64)
    u, v, z = (np.empty(m, np.float32) for _ in range(3))
    n = project_points(
        np.ascontiguousarray(xyz, np.float64),
        np.asarray(camera.C, np.float64),
        R32,
        camera.K.astype(np.float32),
        np.asarray(camera.dist, np.float32),
        np.asarray(lims, np.float32),
        np.float32(near),
        idx,
        u,
        v,
        z,
    )
    out = idx[:n], u[:n], v[:n], z[:n]
    # the chunk's buffers stay alive with views of them: copy when most points are culled
    return tuple(a.copy() for a in out) if n < m // 2 else out


@dataclass(frozen=True)
class RenderOptions:
    """How :func:`render` draws a cloud.

    point_size: "auto" (square footprint of ``ceil(spacing * f / depth)`` px, clipped to
    1..max_point_px, spacing from ``spacing_m`` or ``cloud.spacing()``) or an int (px).
    near_m: points closer than this along the optical axis are ignored.
    surface_tol: points within this relative depth of a pixel's nearest point form its front
    surface, and of those the one projecting closest to the pixel centre is kept.
    occlusion_window (px, odd; 0/1 disables) and occlusion_rel: a point is dropped when its
    depth exceeds the minimum depth in the window by more than ``occlusion_rel`` (relative).
    fill: fill empty pixels whose ``fill_window`` x ``fill_window`` neighbourhood closure
    contains geometry with the colour of nearby valid pixels (Gaussian-weighted, then
    nearest); those pixels are flagged in ``filled`` and keep NaN xyz / range.
    interpolate_px: where the visible points' footprints are at least this many px (with
    ``point_size="auto"``: a near foreground whose points lie farther apart in the image
    than the splats can cover), the surface between them is drawn as triangles (Delaunay
    in the image, perspective-correct interpolation of colour and XYZ: the pixels get real,
    interpolated geometry, ``valid``); triangles with an edge longer than
    ``interpolate_edge`` footprints or a depth spread above ``occlusion_rel`` are not
    drawn (gaps, occlusion edges). 0 (default) disables: for registration the smoothed
    foreground matched the real image worse than none (docs/registration.md, "Ground nearer
    than every match").
    chunk_points: points projected at a time (memory).
    """

    fill: bool = True
    point_size: int | str = "auto"
    spacing_m: float | None = None
    max_point_px: int = 8
    near_m: float = 0.5
    occlusion_window: int = 7
    occlusion_rel: float = 0.08
    fill_window: int = 9
    surface_tol: float = 0.03
    interpolate_px: float = 0.0
    interpolate_edge: float = 3.0
    chunk_points: int = 2_000_000


def render(cloud, camera: Camera, options: RenderOptions | None = None, **changes) -> Rendering:
    """Render ``cloud`` (PointCloud in the camera's CRS) seen by ``camera`` -> Rendering,
    drawn as ``options`` say (default :class:`RenderOptions`), with ``changes`` to them given
    by name (e.g. ``fill=False``)."""
    o = replace(options or RenderOptions(), **changes)
    W, H = camera.width, camera.height
    xyz_all = np.asarray(cloud.xyz)
    rgb_all = np.asarray(cloud.rgb)
    if len(xyz_all) >= 2**31:
        raise InputError("too many points for one rendering (>= 2^31); subsample the cloud")
    if o.point_size == "auto":
        if o.spacing_m:
            spacing = float(o.spacing_m)
        elif hasattr(cloud, "spacing"):
            spacing = float(cloud.spacing())
        else:  # any object with xyz / rgb arrays
            spacing = PointCloud(xyz_all, rgb_all).spacing()
        fixed = None
    else:
        fixed = int(o.point_size)
        if fixed < 1:
            raise InputError(
                f'expected point_size >= 1 or "auto", got {o.point_size!r}', key="render.point_size"
            )
    if not (o.interpolate_px >= 0 and o.interpolate_edge > 0):
        raise InputError(
            "expected interpolate_px >= 0 (px; 0: off) and interpolate_edge > 0 (footprints), "
            f"got {o.interpolate_px!r} and {o.interpolate_edge!r}",
            key="render.interpolate_px",
        )
    f = np.float32(camera.focal_px)
    half_max = (o.max_point_px if fixed is None else fixed) // 2 + 1
    lims = _normalised_limits(camera, margin_px=float(half_max))
    R32 = camera.R.astype(np.float32)

    # project once (kept for both z-buffer passes: ~20 bytes per point in view), with
    # each point's footprint size
    chunks = []
    for start in range(0, len(xyz_all), o.chunk_points):
        idx, u, v, z = _project_chunk(
            xyz_all[start : start + o.chunk_points], camera, R32, lims, o.near_m
        )
        if fixed is None:
            size = np.clip(np.ceil(np.float32(spacing) * f / z), 1, o.max_point_px).astype(np.int8)
        else:
            size = np.full(len(z), fixed, dtype=np.int8)
        chunks.append((u, v, z, size, idx + start))

    # two-pass z-buffer (``_render_kernels``). Pass 1: the nearest depth per pixel. Pass
    # 2: of the points within ``surface_tol`` (relative) of that front depth, the one
    # projecting closest to the pixel centre wins (one int64 key: squared distance in
    # 1/1024 px^2 << 32 | point index). A tolerance relative to each pixel's own front
    # depth has no bucket boundaries; fixed depth buckets let the nearer bucket win across
    # a boundary, which on grazing terrain shifts the rendered texture by a fraction of a
    # pixel (measured 0.1-0.2 px upwards on the sample scene).
    zfront = np.full(W * H, np.inf, dtype=np.float32)
    for u, v, z, size, _ in chunks:
        nearest_depths(u, v, z, size, W, H, zfront)
    tol = np.float32(1.0 + o.surface_tol)
    buf = np.full(W * H, _EMPTY_KEY, dtype=np.int64)
    for u, v, z, size, gidx in chunks:
        nearest_centres(u, v, z, size, gidx, W, H, zfront, tol, buf)
    chunks.clear()

    zw = np.full(H * W, np.inf, dtype=np.float32)  # depth of the kept point (m)
    kept_depths(buf, xyz_all, camera.C, camera.R[2].copy(), _EMPTY_KEY, zw)
    # occlusion clean-up: far points seen through gaps of a closer surface
    if o.occlusion_window and o.occlusion_window > 1:
        kern = np.ones((int(o.occlusion_window), int(o.occlusion_window)), np.uint8)
        local_min = cv2.erode(zw.reshape(H, W), kern, borderType=cv2.BORDER_REPLICATE).ravel()
        limit = local_min * np.float32(1.0 + o.occlusion_rel)
    else:
        limit = zw
    valid = np.zeros(H * W, dtype=bool)
    pidx = np.full(H * W, -1, dtype=np.int64)
    image = np.zeros((H * W, 3), dtype=np.uint8)
    xyz_map = np.full((H * W, 3), np.nan, dtype=np.float64)
    range_map = np.full(H * W, np.nan, dtype=np.float32)
    fill_maps(
        buf, zw, limit, xyz_all, rgb_all, camera.C, _EMPTY_KEY, valid, pidx, image, xyz_map,
        range_map,
    )  # fmt: skip
    valid, pidx, image = valid.reshape(H, W), pidx.reshape(H, W), image.reshape(H, W, 3)
    xyz_map, range_map = xyz_map.reshape(H, W, 3), range_map.reshape(H, W)
    if o.interpolate_px and fixed is None:
        front = np.where(valid, zw.reshape(H, W), np.float32(np.inf))  # after the clean-up
        seen = np.zeros(len(xyz_all), bool)
        seen[pidx[valid]] = True
        surface = _SparseSurface(camera, R32, lims, o, spacing, f)
        surface.draw(xyz_all, rgb_all, np.flatnonzero(seen), front)
        surface.paint(image, xyz_map, range_map, valid, pidx)

    filled = np.zeros((H, W), dtype=bool)
    if o.fill and valid.any() and not valid.all():
        image, filled = _fill_gaps(image, valid, int(o.fill_window))
    return Rendering(image, xyz_map, range_map, valid, filled, pidx)


class _SparseSurface:
    """The interpolated surface of :class:`RenderOptions` ``interpolate_px``: Delaunay
    triangles of the visible points whose footprint is at least that (their image
    positions, px), rasterised with a depth test (``_surface_kernels``)."""

    def __init__(self, camera: Camera, R32, lims, o: RenderOptions, spacing: float, f):
        self.camera, self.R32, self.lims, self.o = camera, R32, lims, o
        self.spacing, self.f = float(spacing), float(f)
        self.drawn = None

    def draw(self, xyz_all, rgb_all, visible, depth) -> None:
        """Triangulate and rasterise the sparse ones of the ``visible`` cloud indices;
        depth (H, W) float32 m (inf: empty) is updated where triangles are drawn."""
        from scipy.spatial import Delaunay, QhullError

        from ._surface_kernels import barycentric_weights, rasterise_triangles

        o = self.o
        idx, u, v, z = _project_chunk(xyz_all[visible], self.camera, self.R32, self.lims, o.near_m)
        size = self.spacing * self.f / z.astype(np.float64)
        sparse = size >= o.interpolate_px
        if sparse.sum() < 3:
            return
        idx, u, v, z, size = idx[sparse], u[sparse], v[sparse], z[sparse], size[sparse]
        uv = np.column_stack([u, v]).astype(np.float64)
        try:
            tri = Delaunay(uv).simplices
        except QhullError:  # degenerate (e.g. collinear) points: nothing to draw
            return
        corners = uv[tri]  # (T, 3, 2)
        edges = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max(axis=1)
        zt = z[tri]
        keep = (edges <= o.interpolate_edge * size[tri].max(axis=1)) & (
            zt.max(axis=1) <= zt.min(axis=1) * (1.0 + o.occlusion_rel)
        )
        tri = np.ascontiguousarray(tri[keep], np.int64)
        owner = np.full(depth.shape, -1, np.int32)
        u64, v64, z64 = uv[:, 0].copy(), uv[:, 1].copy(), z.astype(np.float64)
        rasterise_triangles(tri, u64, v64, z64, depth, o.surface_tol, owner)
        self.drawn = drawn = owner >= 0
        rows, cols = np.nonzero(drawn)
        corners = tri[owner[drawn]]  # (m, 3) vertex indices
        self.weight = barycentric_weights(corners, u64, v64, z64, cols, rows)
        self.cloud_index = visible[idx][corners]  # (m, 3) cloud indices
        self.xyz = np.einsum("mk,mkc->mc", self.weight, xyz_all[self.cloud_index])
        self.rgb = np.einsum("mk,mkc->mc", self.weight, rgb_all[self.cloud_index].astype(float))

    def paint(self, image, xyz_map, range_map, valid, pidx) -> None:
        """Write the drawn pixels into the rendering's maps (in place)."""
        if self.drawn is None:
            return
        d = self.drawn
        image[d] = np.clip(np.rint(self.rgb), 0, 255).astype(np.uint8)
        xyz_map[d] = self.xyz
        range_map[d] = np.linalg.norm(self.xyz - self.camera.C, axis=1)
        valid[d] = True
        pidx[d] = self.cloud_index[np.arange(len(self.weight)), self.weight.argmax(axis=1)]


def _fill_gaps(image: np.ndarray, valid: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Fill empty pixels inside the surface (morphological closing of ``valid``).

    Colour = Gaussian-weighted mean of valid neighbours (sigma ~ window/4), falling back to the
    nearest valid pixel. Returns (image, filled mask)."""
    from scipy import ndimage

    window = max(3, window | 1)
    kern = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (window, window))
    closed = cv2.morphologyEx(
        valid.astype(np.uint8), cv2.MORPH_CLOSE, kern, borderType=cv2.BORDER_CONSTANT, borderValue=0
    ).astype(bool)
    todo = closed & ~valid
    if not todo.any():
        return image, todo
    sigma = max(1.0, window / 4.0)
    wv = valid.astype(np.float32)
    wsum = cv2.GaussianBlur(wv, (0, 0), sigma)
    out = image.copy()
    csum = cv2.GaussianBlur(image.astype(np.float32) * wv[..., None], (0, 0), sigma)
    good = todo & (wsum > 1e-3)
    out[good] = np.clip(np.rint(csum[good] / wsum[good, None]), 0, 255).astype(np.uint8)
    rest = todo & ~good
    if rest.any():
        _, (ri, ci) = ndimage.distance_transform_edt(~valid, return_indices=True)
        out[rest] = image[ri[rest], ci[rest]]
    return out, todo


__all__ = ["Rendering", "render"]
