"""Coloured point clouds in the project CRS: LAS/LAZ files or a DEM + orthophoto pair.

A :class:`PointCloud` holds ``xyz`` (N, 3) float64 E, N, H metres in the project CRS
(default EPSG:2056, LV95 + LN02 heights) and ``rgb`` (N, 3) uint8 colours. Readers take the
CRS from the file itself (LAS WKT / GeoTIFF VLR, GeoTIFF CRS); the configured
``pointcloud.crs`` is only a fallback for files that carry none.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from affine import Affine
from pyproj import CRS

from .crs import get_crs, transform_xyz
from .errors import CRSError, InputError, MissingFileError
from .io_utils import atomic_path

#: colour sources of :func:`read_pointcloud` (``[pointcloud] colour``)
COLOURS = ("rgb", "intensity")

CHUNK_POINTS = 2_000_000  # points read per laspy chunk (bounded temporary memory)


@dataclass
class PointCloud:
    """Coloured 3D points.

    xyz: (N, 3) float64, E, N, H (m) in ``crs``. rgb: (N, 3) uint8. crs: CRS text
    (e.g. "EPSG:2056"). time: acquisition date/time as text (optional). source: file name(s).
    """

    xyz: np.ndarray
    rgb: np.ndarray
    crs: str = "EPSG:2056"
    time: str | None = None
    source: str | None = None
    n_source: int | None = None  # points in the source before subsampling (None: len)
    _spacing: float | None = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        self.xyz = np.ascontiguousarray(np.asarray(self.xyz, dtype=np.float64).reshape(-1, 3))
        rgb = np.asarray(self.rgb)
        if rgb.ndim == 1 and rgb.size == len(self.xyz):  # grey values
            rgb = np.repeat(rgb[:, None], 3, axis=1)
        self.rgb = np.ascontiguousarray(rgb.reshape(-1, 3).astype(np.uint8, copy=False))
        if len(self.rgb) != len(self.xyz):
            raise InputError(
                f"expected as many colours as points, got {len(self.rgb)} colours "
                f"for {len(self.xyz)} points",
                path=self.source,
            )

    def __len__(self) -> int:
        return len(self.xyz)

    @property
    def bounds(self) -> tuple[float, float, float, float, float, float]:
        """(xmin, ymin, zmin, xmax, ymax, zmax) in metres."""
        if len(self.xyz) == 0:
            return (math.nan,) * 6
        # per column: numpy's axis-0 reduction of an (N, 3) array is ~7x slower
        lo = [float(self.xyz[:, i].min()) for i in range(3)]
        hi = [float(self.xyz[:, i].max()) for i in range(3)]
        return (lo[0], lo[1], lo[2], hi[0], hi[1], hi[2])

    @property
    def centroid(self) -> np.ndarray:
        """(3,) mean E, N, H (m)."""
        return self.xyz.mean(axis=0)

    def subsample(self, max_points: int, seed: int = 0) -> PointCloud:
        """Random subset of at most ``max_points`` points (same CRS); self if already small."""
        if len(self) <= max_points:
            return self
        idx = subsample_indices(len(self), max_points, seed)
        return PointCloud(
            self.xyz[idx],
            self.rgb[idx],
            self.crs,
            self.time,
            self.source,
            self.n_source or len(self),
        )

    def spacing(self) -> float:
        """Mean point spacing (m) on the surface, estimated from the occupied plan area.

        Bins a random subset of up to 200 000 points into square cells holding ~16 subset
        points each; occupied area / N gives the mean area per point. Cached.
        """
        if self._spacing is not None:
            return self._spacing
        n = len(self)
        if n < 2:
            self._spacing = 1.0
            return self._spacing
        sub = self.xyz[np.random.default_rng(0).choice(n, min(n, 200_000), replace=False), :2]
        lo, hi = sub.min(axis=0), sub.max(axis=0)
        ext = np.maximum(hi - lo, 1e-6)
        cell = math.sqrt(float(ext[0] * ext[1]) / max(len(sub) / 16.0, 1.0))
        cell = max(cell, 1e-3 * float(ext.max()))
        ij = np.floor((sub - lo) / cell).astype(np.int64)
        occupied = len(np.unique(ij[:, 0] * (int(ext[1] / cell) + 2) + ij[:, 1]))
        self._spacing = float(math.sqrt(occupied * cell * cell / n))
        return self._spacing


def subsample_indices(n: int, max_points: int, seed: int = 0) -> np.ndarray:
    """Sorted indices of a random subset of ``max_points`` of ``n`` points (all when
    ``n <= max_points``); the same for the same ``(n, max_points, seed)``."""
    if n <= max_points:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, int(max_points), replace=False))


# ---- CRS helpers --------------------------------------------------------------------------
def _horizontal(crs):
    """Horizontal part of a (possibly compound) pyproj CRS."""
    if crs is not None and crs.is_compound and crs.sub_crs_list:
        return crs.sub_crs_list[0]
    return crs


def _crs_text(crs) -> str:
    auth = crs.to_authority(min_confidence=90)
    return f"{auth[0]}:{auth[1]}" if auth else crs.to_wkt()


def _resolve_crs(file_crs, config_crs, path, key="pointcloud.crs"):
    """Pick the source CRS (pyproj.CRS, horizontal part): the file's wins over the config."""
    cfg = get_crs(config_crs, path=path, key=key) if config_crs else None
    if file_crs is None:
        if cfg is None:
            raise CRSError(
                "the file carries no CRS and none is configured: set pointcloud.crs "
                '(e.g. "EPSG:2056")',
                path=path,
                key=key,
            )
        return _horizontal(cfg)
    fh = _horizontal(file_crs)
    if cfg is not None and not fh.equals(_horizontal(cfg), ignore_axis_order=True):
        warnings.warn(
            f"{path}: the file's CRS {_crs_text(fh)!r} differs from the configured "
            f"pointcloud.crs {config_crs!r}; using the file's CRS",
            UserWarning,
            stacklevel=3,
        )
    return fh


def _needs_transform(src, project_crs: str) -> bool:
    return not src.equals(_project_horizontal(project_crs), ignore_axis_order=True)


def _project_horizontal(project_crs: str):
    return _horizontal(CRS.from_user_input(project_crs))


def _transform_target(project_crs: str) -> str:
    """Horizontal part of the project CRS as text: heights pass through unchanged (LN02 in,
    LN02 out; no vertical datum conversion is done)."""
    return _crs_text(_project_horizontal(project_crs))


# ---- LAS / LAZ ----------------------------------------------------------------------------
def _scale_colour(rgb16: np.ndarray) -> np.ndarray:
    """(N, 3) uint16 LAS colours -> uint8; values that never exceed 255 are kept as 8-bit."""
    if len(rgb16) and int(rgb16.max()) <= 255:
        return rgb16.astype(np.uint8)
    return (rgb16 >> 8).astype(np.uint8)


def _intensity_to_grey(inten: np.ndarray) -> np.ndarray:
    """(N,) intensity -> uint8 grey, stretched between the 1st and 99th percentile."""
    if len(inten) == 0:
        return np.zeros(0, np.uint8)
    lo, hi = np.percentile(inten[:: max(1, len(inten) // 100_000)], [1, 99])
    hi = max(hi, lo + 1)
    return np.clip((inten.astype(np.float32) - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)


def read_pointcloud(
    path,
    *,
    crs: str | None = None,
    colour: str = "rgb",
    project_crs: str = "EPSG:2056",
    max_points: int | None = None,
    seed: int = 0,
) -> PointCloud:
    """Read a LAS/LAZ file -> PointCloud (xyz in ``project_crs``, rgb uint8).

    path: .las / .laz (LAZ via laspy's lazrs backend). crs: the configured
    ``pointcloud.crs``, used only when the file carries no CRS (the file's CRS wins, with a
    warning when they differ; only horizontal CRSs are compared and transformed, heights pass
    through unchanged). colour: "rgb" (16-bit LAS colours scaled to 8-bit) or
    "intensity" (grey). Reads in chunks of ``CHUNK_POINTS`` so that only the output arrays
    are held in full. max_points: keep a random subset of this many points (chosen by
    :func:`subsample_indices` with ``seed``, the same as :meth:`PointCloud.subsample`),
    selected chunk by chunk so only the subset is held; ``n_source`` of the result gives
    the file's point count.
    """
    import laspy

    path = Path(path)
    if not path.is_file():
        raise MissingFileError(
            "point cloud not found (expected a .las/.laz file)", path=path, key="pointcloud.path"
        )
    if colour not in COLOURS:
        raise InputError(
            f"expected colour one of {list(COLOURS)}, got {colour!r}",
            path=path,
            key="pointcloud.colour",
        )
    try:
        reader = laspy.open(str(path))
    except Exception as exc:  # laspy raises LaspyException / OSError variants
        raise InputError(
            f"cannot read LAS/LAZ file ({exc})", path=path, key="pointcloud.path"
        ) from None
    with reader:
        header = reader.header
        n = int(header.point_count)
        if n == 0:
            raise InputError(
                "the point cloud is empty (0 points); expected a LAS/LAZ file with points",
                path=path,
                key="pointcloud.path",
            )
        dims = set(header.point_format.dimension_names)
        if colour == "rgb" and not {"red", "green", "blue"} <= dims:
            raise InputError(
                f"the file has no RGB colours (point format "
                f"{header.point_format.id}); set pointcloud.colour = "
                '"intensity" or use a coloured point cloud',
                path=path,
                key="pointcloud.colour",
            )
        try:
            file_crs = header.parse_crs()
        except Exception:  # unparsable VLR: treat as missing but say so
            warnings.warn(
                f"{path}: cannot parse the CRS VLR; falling back to pointcloud.crs",
                UserWarning,
                stacklevel=2,
            )
            file_crs = None
        src = _resolve_crs(file_crs, crs, path)
        transform = _needs_transform(src, project_crs)
        src_text = _crs_text(src)
        dst_text = _transform_target(project_crs) if transform else project_crs

        keep = subsample_indices(n, max_points if max_points is not None else n, seed)
        n_out = len(keep)
        xyz = np.empty((n_out, 3), dtype=np.float64)
        col = (
            np.empty((n_out, 3), dtype=np.uint16)
            if colour == "rgb"
            else np.empty(n_out, np.float32)
        )
        i = start = 0
        for pts in reader.chunk_iterator(CHUNK_POINTS):
            m = len(pts)
            if n_out == n:  # every point: a view, not a copy by index
                sel, k = slice(None), m
            else:
                sel = keep[np.searchsorted(keep, start) : np.searchsorted(keep, start + m)] - start
                k = len(sel)
            start += m
            if transform:
                block = np.column_stack(
                    [np.asarray(pts.x)[sel], np.asarray(pts.y)[sel], np.asarray(pts.z)[sel]]
                )
                xyz[i : i + k] = transform_xyz(block, src_text, dst_text)
            else:  # straight into the output's columns
                for c, scaled in enumerate((pts.x, pts.y, pts.z)):
                    xyz[i : i + k, c] = np.asarray(scaled)[sel]
            if colour == "rgb":
                col[i : i + k, 0] = np.asarray(pts.red)[sel]
                col[i : i + k, 1] = np.asarray(pts.green)[sel]
                col[i : i + k, 2] = np.asarray(pts.blue)[sel]
            else:
                col[i : i + k] = np.asarray(pts.intensity)[sel]
            i += k
    xyz, col = xyz[:i], col[:i]
    rgb = _scale_colour(col) if colour == "rgb" else _intensity_to_grey(col)
    when = None
    try:
        if header.date is not None:
            when = header.date.isoformat()
    except Exception:
        when = None
    return PointCloud(xyz, rgb, project_crs, when, str(path), n)


def write_las(path, cloud: PointCloud) -> None:
    """Write ``cloud`` as LAS 1.4 point format 7 (16-bit RGB) with a WKT CRS VLR, atomically.

    A .laz suffix writes LAZ (lazrs). Scales 1 mm, offsets at the lower bounds.
    """
    import laspy

    header = laspy.LasHeader(point_format=7, version="1.4")
    lo = np.floor(cloud.xyz.min(axis=0)) if len(cloud) else np.zeros(3)
    header.offsets = lo
    header.scales = np.array([0.001, 0.001, 0.001])
    if cloud.crs:
        header.add_crs(CRS.from_user_input(cloud.crs))
    las = laspy.LasData(header)
    las.x, las.y, las.z = cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]
    rgb16 = cloud.rgb.astype(np.uint16) * 257
    las.red, las.green, las.blue = rgb16[:, 0], rgb16[:, 1], rgb16[:, 2]
    with atomic_path(path) as tmp:
        las.write(str(tmp))


# ---- DEM + orthophoto ---------------------------------------------------------------------
def pointcloud_from_dem(
    dem_path, ortho_path, *, project_crs: str = "EPSG:2056", crs: str | None = None, step: int = 1
) -> PointCloud:
    """DEM GeoTIFF + orthophoto GeoTIFF -> PointCloud, one point per DEM cell.

    E, N: the cell centre; H: the DEM value (nodata cells dropped). Colour: the orthophoto
    averaged over the cell footprint (rasterio warp, so a finer orthophoto and another CRS
    are handled); a one-band orthophoto gives grey. step: keep every step-th cell in both
    directions (the colour is then averaged over the step x step cell footprint centred on
    the kept cell). crs: fallback CRS for a
    DEM without one (the file's wins). The swissALTI3D + SWISSIMAGE case.
    """
    import rasterio
    from rasterio.warp import Resampling, reproject

    dem_path, ortho_path = Path(dem_path), Path(ortho_path)
    for p, key in ((dem_path, "pointcloud.dem"), (ortho_path, "pointcloud.orthophoto")):
        if not p.is_file():
            raise MissingFileError("raster not found (expected a GeoTIFF)", path=p, key=key)
    step = max(1, int(step))
    with rasterio.open(dem_path) as dem:
        band = dem.read(1, masked=True)[::step, ::step]
        dem_crs = dem.crs
        src = _resolve_crs(_as_pyproj(dem_crs), crs, dem_path, key="pointcloud.crs")
        t = (
            dem.transform
            @ Affine.translation(0.5 - step / 2.0, 0.5 - step / 2.0)
            @ Affine.scale(step)
        )
    h, w = band.shape
    ok = ~np.ma.getmaskarray(band) & np.isfinite(np.ma.filled(band.astype(np.float64), np.nan))
    if not ok.any():
        raise InputError("the DEM holds no valid cells", path=dem_path, key="pointcloud.dem")
    rows, cols = np.nonzero(ok)
    e = t.c + (cols + 0.5) * t.a + (rows + 0.5) * t.b
    nn = t.f + (cols + 0.5) * t.d + (rows + 0.5) * t.e
    z = np.ma.filled(band, np.nan)[rows, cols].astype(np.float64)

    with rasterio.open(ortho_path) as ortho:
        nb = min(ortho.count, 3)
        if ortho.crs is None and dem_crs is None and crs is None:
            raise CRSError("the orthophoto carries no CRS", path=ortho_path, key="pointcloud.crs")
        dst = np.zeros((nb, h, w), dtype=np.float32)
        reproject(
            source=rasterio.band(ortho, list(range(1, nb + 1))),
            destination=dst,
            src_crs=ortho.crs or dem_crs or src.to_wkt(),
            dst_transform=t,
            dst_crs=dem_crs or src.to_wkt(),
            resampling=Resampling.average,
            src_nodata=ortho.nodata,
            dst_nodata=0,
        )
        is16 = np.dtype(ortho.dtypes[0]).itemsize > 1
    vals = dst[:, rows, cols].T
    if is16 and vals.size and vals.max() > 255:
        vals = vals / 257.0
    rgb = np.clip(np.rint(vals), 0, 255).astype(np.uint8)
    if nb < 3:
        rgb = np.repeat(rgb[:, :1], 3, axis=1)
    xyz = np.column_stack([e, nn, z])
    if _needs_transform(src, project_crs):
        xyz = transform_xyz(xyz, _crs_text(src), _transform_target(project_crs))
    return PointCloud(xyz, rgb, project_crs, None, f"{dem_path} + {ortho_path}")


def _as_pyproj(rio_crs):
    if rio_crs is None:
        return None

    return CRS.from_wkt(rio_crs.to_wkt())


def check_camera_in_cloud(camera, cloud: PointCloud, *, path=None, margin_m: float = 2000.0):
    """InputError when the camera centre lies outside the point cloud's extent (+ a margin of
    ``margin_m`` or 3x the extent's horizontal diagonal, whichever is larger: a webcam often
    stands 1-2 km from the slope its cloud covers; a cloud of another place or CRS is km off)."""
    xmin, ymin, zmin, xmax, ymax, zmax = cloud.bounds
    E, N, _ = camera.C
    margin_m = max(margin_m, 3.0 * float(np.hypot(xmax - xmin, ymax - ymin)))
    if not (xmin - margin_m <= E <= xmax + margin_m and ymin - margin_m <= N <= ymax + margin_m):
        raise InputError(
            f"the camera position ({E:.1f}, {N:.1f}) lies outside the point cloud extent "
            f"E {xmin:.1f}..{xmax:.1f}, N {ymin:.1f}..{ymax:.1f} (+{margin_m:.0f} m); check "
            "camera.position and the point cloud's CRS",
            path=path,
            key="camera.position",
        )
