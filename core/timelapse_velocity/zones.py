"""Zones: polygons that split the view into stable ground and moving landforms.

A zone file is any OGR vector layer (GeoPackage, Shapefile, GeoJSON...) with a text field
(default ``zone``) such as ``stable`` / ``moving``; values are normalised to lower case. The
stable zone feeds the level of detection (LoD). When no file is given, :func:`derive_zones`
proposes stable / moving polygons from the tracks themselves (attribute ``derived=True``).
All geometry is in the project CRS (default EPSG:2056, metres).

For the library (docs/library.md) zones can also be built in memory: polygons
(:func:`zones_from_polygons`), lists of point ids (:func:`zones_from_point_ids` ->
:class:`PointZones`) or a label raster (:func:`zones_from_raster`: a map raster becomes
polygons, an image-aligned one :class:`ImageZones`); :func:`label_points` labels the rows of
a track or velocity table with any of them.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from affine import Affine

from .displacements import displacement_intervals
from .errors import CRSError, InputError, MissingFileError
from .io_utils import atomic_path

log = logging.getLogger(__name__)

UNASSIGNED = "unassigned"
STABLE = "stable"
MOVING = "moving"


def read_zones(path, *, project_crs: str = "EPSG:2056", field: str = "zone", layer=None):
    """Read zone polygons -> GeoDataFrame[zone (str, lower case), geometry] in ``project_crs``.

    Raises MissingFileError when the file is absent, CRSError when the layer has no CRS,
    InputError when ``field`` is missing or the layer holds no polygon.
    """
    import geopandas as gpd

    path = Path(path)
    if not path.exists():
        raise MissingFileError(
            "zone file not found; expected an OGR vector layer (e.g. GeoPackage) with polygons",
            path=path,
            key="zones.path",
        )
    try:
        gdf = gpd.read_file(path, layer=layer)
    except Exception as exc:  # pyogrio raises DataSourceError / DataLayerError
        raise InputError(
            f"cannot read zones as a vector layer ({exc})", path=path, key="zones.path"
        ) from None
    if gdf.crs is None:
        raise CRSError(
            f"the zone layer carries no CRS; expected polygons with a CRS (e.g. {project_crs})",
            path=path,
            key="zones.path",
        )
    if field not in gdf.columns:
        raise InputError(
            f"field {field!r} not found; the layer has {list(gdf.columns)}; "
            "expected a text field with values such as 'stable' / 'moving'",
            path=path,
            key="zones.field",
        )
    gdf = gdf[~(gdf.geometry.is_empty | gdf.geometry.isna())]
    gdf = gdf[gdf.geometry.geom_type.isin(["Polygon", "MultiPolygon"])]
    if gdf.empty:
        raise InputError(
            "no polygon in the zone layer; expected Polygon / MultiPolygon features",
            path=path,
            key="zones.path",
        )
    out = gpd.GeoDataFrame(
        {"zone": gdf[field].astype(str).str.strip().str.lower().to_numpy()},
        geometry=gdf.geometry.to_numpy(),
        crs=gdf.crs,
    ).to_crs(project_crs)
    out["geometry"] = out.geometry.make_valid()
    return out.reset_index(drop=True)


def assign_zones(E, N, zones) -> np.ndarray:
    """Zone name of each point: E, N (N,) metres in the zones' CRS -> (N,) array of str.

    ``zones``: GeoDataFrame (or DataFrame with ``zone`` and shapely ``geometry``). A point in
    no polygon (or with NaN coordinates) gets ``"unassigned"``. Where polygons overlap, any
    zone other than ``stable`` wins over ``stable``, then file order.
    """
    import shapely

    E = np.asarray(E, dtype=np.float64).ravel()
    N = np.asarray(N, dtype=np.float64).ravel()
    out = np.full(E.shape, UNASSIGNED, dtype=object)
    if zones is None or len(zones) == 0:
        return out
    ok = np.isfinite(E) & np.isfinite(N)
    names = [str(z) for z in zones["zone"]]
    order = sorted(range(len(names)), key=lambda i: (names[i] == STABLE, i))
    free = ok.copy()
    for i in order:
        geom = zones.geometry.iloc[i]
        if geom is None or geom.is_empty:
            continue
        inside = np.zeros_like(free)
        inside[free] = shapely.contains_xy(geom, E[free], N[free])
        out[inside] = names[i]
        free &= ~inside
    return out


def moving_pixels(
    xyz_map: np.ndarray, zones, *, step: int = 4, margin_px: int | None = None
) -> np.ndarray:
    """(H, W) bool: pixels of a rendered XYZ map (H, W, 3; E, N, H in the zones' CRS, NaN
    where empty) whose ground lies in a zone other than ``stable``, looked up every ``step``
    px and dilated by ``margin_px`` (default 1 % of the width, at least ``step``) for ground
    moving out of its polygon and for the lookup's coarseness."""
    h, w = xyz_map.shape[:2]
    xyz = xyz_map[::step, ::step]
    label = assign_zones(xyz[..., 0], xyz[..., 1], zones).reshape(xyz.shape[:2])
    moving = ((label != STABLE) & (label != UNASSIGNED)).astype(np.uint8)
    full = cv2.resize(
        moving, (xyz.shape[1] * step, xyz.shape[0] * step), interpolation=cv2.INTER_NEAREST
    )[:h, :w]
    r = max(step, int(round(0.01 * w))) if margin_px is None else int(margin_px)
    return cv2.dilate(full, np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0


def zones_at_pixels(xyz_map: np.ndarray, xy: np.ndarray, zones) -> np.ndarray:
    """Zone label (object array, or 'unassigned') of each (N, 2) image pixel ``xy``, through
    the (H, W, 3) rendered ground coordinates ``xyz_map`` of the reference frame."""
    ix = np.clip(np.round(xy[:, 0]).astype(int), 0, xyz_map.shape[1] - 1)
    iy = np.clip(np.round(xy[:, 1]).astype(int), 0, xyz_map.shape[0] - 1)
    p = xyz_map[iy, ix]
    return np.asarray(assign_zones(p[:, 0], p[:, 1], zones), dtype=object)


def zone_pixel_masks(
    xyz_map: np.ndarray, zones, zone: str = STABLE, *, step: int = 2
) -> list[np.ndarray]:
    """One (H, W) bool mask per polygon named ``zone``: the pixels of a rendered XYZ map
    (H, W, 3; E, N, H in the zones' CRS, NaN where empty) whose ground lies in that polygon
    and is labelled ``zone`` by :func:`assign_zones` (overlaps follow its precedence),
    looked up every ``step`` px. Empty list without such polygons."""
    import shapely

    if zones is None or len(zones) == 0:
        return []
    h, w = xyz_map.shape[:2]
    xyz = xyz_map[::step, ::step]
    E, N = xyz[..., 0].ravel(), xyz[..., 1].ravel()
    label = assign_zones(E, N, zones)
    ok = (label == zone) & np.isfinite(E) & np.isfinite(N)
    out = []
    for name, geom in zip(zones["zone"], zones.geometry):
        if str(name) != zone or geom is None or geom.is_empty:
            continue
        inside = np.zeros(E.shape, bool)
        inside[ok] = shapely.contains_xy(geom, E[ok], N[ok])
        small = inside.reshape(xyz.shape[:2]).astype(np.uint8)
        full = cv2.resize(
            small, (xyz.shape[1] * step, xyz.shape[0] * step), interpolation=cv2.INTER_NEAREST
        )[:h, :w]
        out.append(full > 0)
    return out


def _track_medians(data: pd.DataFrame) -> pd.DataFrame:
    """Per track coherent 3D velocity ``v`` (m/day) and median start position (E, N).

    With displacements (dx_m, dy_m, dz_m, dt_days) ``v`` = |sum of displacements| / sum of
    days (coherent motion accumulates, noise and back-and-forth jumps do not); otherwise the
    median of v3d_m_per_day.
    """
    if "v3d_m_per_day" not in data.columns:
        data = displacement_intervals(data)
    d = data[np.isfinite(data["v3d_m_per_day"]) & np.isfinite(data["E"]) & np.isfinite(data["N"])]
    key = "track_id" if "track_id" in d.columns else d.index
    agg = dict(v=("v3d_m_per_day", "median"), E=("E", "median"), N=("N", "median"))
    if "sigma_m" in d.columns and "dt_days" in d.columns:
        d = d.assign(sigma_v=d["sigma_m"] / d["dt_days"])
        agg["sigma_v"] = ("sigma_v", "median")
    coherent = all(c in d.columns for c in ("dx_m", "dy_m", "dz_m", "dt_days"))
    if coherent:
        agg.update(
            sx=("dx_m", "sum"), sy=("dy_m", "sum"), sz=("dz_m", "sum"), sdt=("dt_days", "sum")
        )
    out = d.groupby(key).agg(**agg).reset_index(drop=True)
    if coherent:
        out["v"] = np.sqrt(out.sx**2 + out.sy**2 + out.sz**2) / out.sdt
        out = out.drop(columns=["sx", "sy", "sz", "sdt"])
    return out


def estimate_noise(v_track, *, k: float = 4.0, max_iter: int = 50) -> tuple[float, float]:
    """Noise level of per-track velocities (m/day) -> (noise, split), both m/day.

    The slowest population is found by one-sided clipping that starts from the slowest 20 %
    of the tracks and grows: S = {v <= median(S) + k * 1.4826 * MAD(S)} until it stops
    changing (the SD replaces a zero MAD, e.g. for quantised velocities). ``split`` is that final
    bound (a track above it moves); ``noise`` is the 95th
    percentile of S (the LoD-like noise level). Pure noise converges to (nearly) all tracks.
    """
    v = np.asarray(v_track, dtype=float)
    v = v[np.isfinite(v)]
    if v.size < 10:
        raise InputError(
            f"too few tracks ({v.size}) to derive zones; expected >= 10 tracks "
            "with valid 3D positions",
            key="zones.path",
        )
    split = float(np.percentile(v, 20))
    for _ in range(max_iter):
        S = v[v <= split]
        m = np.median(S)
        scale = 1.4826 * np.median(np.abs(S - m))
        if scale <= 0:  # quantised values (many exact zeros)
            scale = np.std(S) if np.std(S) > 0 else np.percentile(v, 50) - m
        new = float(m + k * scale)
        new = max(new, split)  # the set only grows: convergence is monotone
        if np.isclose(new, split, rtol=1e-9, atol=0.0):
            break
        split = new
    S = v[v <= split]
    return float(np.percentile(S, 95)), split


def derive_zones(
    velocities_or_tracks: pd.DataFrame,
    *,
    noise_m_per_day: float | None = None,
    cell_m: float | None = None,
    min_cells: int = 4,
    crs: str = "EPSG:2056",
):
    """Propose stable / moving polygons from the tracks -> GeoDataFrame[zone, derived, ...].

    ``velocities_or_tracks``: a velocities table (v3d_m_per_day, E, N, track_id) or a
    ``tracks3d`` table (converted to consecutive-frame intervals first). Each track gets its
    coherent 3D velocity (|sum of its displacements| / days; median v3d without them); a track
    moves when that exceeds ``noise_m_per_day`` (default: the
    clipping bound of :func:`estimate_noise`; the column noise_m_per_day then holds the
    p95 of the slow population). The tracks' extent is cut into square cells of
    ``cell_m`` metres (default: 2x the mean point spacing); a cell is moving when at least
    half of its tracks move; moving cells are merged, closed (buffer +/- cell/2) and parts
    smaller than ``min_cells`` cells dropped. ``stable`` = convex hull of all tracks
    (buffered by cell/2) minus ``moving``; it is left out when the slow tracks move faster
    than 3x their expected error (median sigma_m / dt_days), e.g. when everything moves. Columns:
    zone, derived (True), noise_m_per_day,
    cell_m, n_tracks, geometry.
    """
    import geopandas as gpd
    import shapely

    med = _track_medians(velocities_or_tracks)
    if len(med) < 10:
        raise InputError(
            f"too few tracks ({len(med)}) to derive zones; give a zone file "
            "with a 'stable' polygon",
            key="zones.path",
        )
    if noise_m_per_day is None:
        noise, split = estimate_noise(med["v"].to_numpy())
    else:
        noise = split = float(noise_m_per_day)
    E, N, v = med["E"].to_numpy(), med["N"].to_numpy(), med["v"].to_numpy()
    # A "stable" population must move no faster than its expected error allows; otherwise
    # everything moves (e.g. uniformly) and no stable ground can be derived.
    stable_possible = True
    if "sigma_v" in med.columns and np.isfinite(med["sigma_v"]).any():
        sigma_v = float(np.nanmedian(med["sigma_v"]))
        slow = v[v <= split]
        if slow.size and np.median(slow) > 3.0 * sigma_v:
            stable_possible = False
            log.warning(
                "slowest tracks move %.4f m/day, > 3x their expected error "
                "%.4f m/day: no stable zone derived",
                float(np.median(slow)),
                sigma_v,
            )
    pts = shapely.points(E, N)
    hull = shapely.convex_hull(shapely.multipoints(np.column_stack([E, N])))
    if cell_m is None:
        spacing = np.sqrt(max(hull.area, 1.0) / len(med))
        cell_m = float(max(2.0 * spacing, 0.5))
    moving_flag = v > split
    ix = np.floor((E - E.min()) / cell_m).astype(np.int64)
    iy = np.floor((N - N.min()) / cell_m).astype(np.int64)
    cells = pd.DataFrame({"ix": ix, "iy": iy, "m": moving_flag}).groupby(["ix", "iy"])["m"].mean()
    boxes = [
        shapely.box(
            E.min() + i * cell_m,
            N.min() + j * cell_m,
            E.min() + (i + 1) * cell_m,
            N.min() + (j + 1) * cell_m,
        )
        for (i, j), frac in cells.items()
        if frac >= 0.5
    ]
    area_domain = hull.buffer(cell_m / 2)
    moving = shapely.unary_union(boxes) if boxes else shapely.Polygon()
    if not moving.is_empty:
        moving = moving.buffer(cell_m / 2).buffer(-cell_m / 2)
        parts = getattr(moving, "geoms", [moving])
        parts = [p for p in parts if p.area >= min_cells * cell_m**2]
        moving = shapely.unary_union(parts) if parts else shapely.Polygon()
        moving = moving.intersection(area_domain)
    stable = area_domain.difference(moving) if not moving.is_empty else area_domain
    rows = []
    for name, geom in ((STABLE, stable), (MOVING, moving)):
        if geom.is_empty or (name == STABLE and not stable_possible):
            continue
        n = int(shapely.contains(geom, pts).sum())
        rows.append(
            {
                "zone": name,
                "derived": True,
                "noise_m_per_day": noise,
                "cell_m": cell_m,
                "n_tracks": n,
                "geometry": geom,
            }
        )
    log.info(
        "derived zones: noise %.4f m/day, cell %.1f m, %d moving tracks of %d",
        noise,
        cell_m,
        int(moving_flag.sum()),
        len(med),
    )
    if not rows:
        return gpd.GeoDataFrame(
            {"zone": [], "derived": [], "noise_m_per_day": [], "cell_m": [], "n_tracks": []},
            geometry=[],
            crs=crs,
        )
    return gpd.GeoDataFrame(rows, geometry="geometry", crs=crs)


def write_zones(path, gdf, *, layer: str = "zones") -> Path:
    """Write zones as a GeoPackage layer, atomically (temp file renamed over ``path``)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        gdf.to_file(tmp, layer=layer, driver="GPKG")
    return path


# ----------------------------------------------------------------------------- constructors
# Zones come as polygons in the project CRS (a GeoDataFrame[zone, geometry], the form
# read_zones returns and every stage uses), or, for the library, as lists of point ids
# (PointZones) or as a label raster aligned with the reference image (ImageZones).
# label_points gives the zone of each row of a track or velocity table for all three.


def _zone_name(name) -> str:
    text = str(name).strip().lower()
    if not text:
        raise InputError(
            f"empty zone name {name!r}; expected names such as 'stable', 'moving'", key="zones"
        )
    return text


def zones_from_polygons(polygons, *, crs: str = "EPSG:2056", project_crs: str = "EPSG:2056"):
    """Zone polygons from memory -> GeoDataFrame[zone, geometry] in ``project_crs`` (the
    form of :func:`read_zones`).

    polygons: mapping zone name -> a shapely (Multi)Polygon, a list of them, or one ring as
    a sequence of (E, N) vertices in ``crs``; e.g. ``{"stable": [(E0, N0), (E1, N1), ...],
    "moving": shapely_polygon}``. Names are lower-cased.
    """
    import geopandas as gpd
    import shapely

    if not isinstance(polygons, dict) or not polygons:
        raise InputError("expected a non-empty mapping zone name -> polygon(s)", key="zones")
    names, geoms = [], []
    for name, value in polygons.items():
        zone = _zone_name(name)
        items = (
            value
            if isinstance(value, (list, tuple)) and value and isinstance(value[0], shapely.Geometry)
            else [value]
        )
        for item in items:
            if not isinstance(item, shapely.Geometry):
                ring = np.asarray(item, dtype=float)
                if ring.ndim != 2 or ring.shape[1] != 2 or len(ring) < 3:
                    raise InputError(
                        f"zone {zone!r}: expected a polygon or >= 3 (E, N) "
                        f"vertices, got shape {ring.shape}",
                        key="zones",
                    )
                item = shapely.Polygon(ring)
            if item.geom_type not in ("Polygon", "MultiPolygon") or item.is_empty:
                raise InputError(
                    f"zone {zone!r}: expected a non-empty Polygon or "
                    f"MultiPolygon, got {item.geom_type}",
                    key="zones",
                )
            names.append(zone)
            geoms.append(item)
    out = gpd.GeoDataFrame({"zone": names}, geometry=geoms, crs=crs).to_crs(project_crs)
    out["geometry"] = out.geometry.make_valid()
    return out.reset_index(drop=True)


def _id_text(value) -> str:
    """A point id as text: 17, 17.0, np.int64(17) and "17" are all "17"."""
    if isinstance(value, (float, np.floating)) and float(value).is_integer():
        value = int(value)
    return str(value).strip()


@dataclass(frozen=True, eq=False)
class PointZones:
    """Zones as lists of point ids: ``zone_of`` id (text) -> zone name; ``key`` the
    column the ids are matched against ("track_id" or "name"). Rows whose id is not listed
    are "unassigned". Build with :func:`zones_from_point_ids`."""

    zone_of: dict
    key: str = "track_id"
    source = "point_ids"

    def labels_for(self, table: pd.DataFrame) -> np.ndarray:
        """(N,) zone name of each row of ``table`` (a track or velocity table)."""
        if self.key not in table.columns:
            raise InputError(
                f"the table has no column {self.key!r} to match the zones' point "
                f"ids against; it has {list(table.columns)}",
                key="zones",
            )
        ids = table[self.key].map(_id_text)
        return ids.map(self.zone_of).fillna(UNASSIGNED).to_numpy(object)

    def names(self) -> list[str]:
        return sorted(set(self.zone_of.values()))


def zones_from_point_ids(ids_by_zone, *, key: str = "track_id") -> PointZones:
    """Zones from published lists of point ids -> :class:`PointZones`.

    ids_by_zone: mapping zone name -> ids, e.g. ``{"moving": [12, 13, 40], "stable": [...]}``;
    ``key``: what the ids are, "track_id" (the tracks' track_id column; from
    :func:`sequence_tracking.track_sequence` with one batch this is the query index) or
    "name" (named or survey points). An id listed in two zones is an error.
    """
    if key not in ("track_id", "name"):
        raise InputError(f"expected key 'track_id' or 'name', got {key!r}", key="zones")
    if not isinstance(ids_by_zone, dict) or not ids_by_zone:
        raise InputError("expected a non-empty mapping zone name -> list of point ids", key="zones")
    zone_of: dict = {}
    for name, ids in ids_by_zone.items():
        zone = _zone_name(name)
        if isinstance(ids, (str, bytes)) or not hasattr(ids, "__iter__"):
            raise InputError(
                f"zone {zone!r}: expected a list of point ids, got {ids!r}", key="zones"
            )
        for value in ids:
            pid = _id_text(value)
            if zone_of.get(pid, zone) != zone:
                raise InputError(
                    f"point id {pid!r} is listed in zones {zone_of[pid]!r} and "
                    f"{zone!r}; expected each id in one zone",
                    key="zones",
                )
            zone_of[pid] = zone
    return PointZones(zone_of=zone_of, key=key)


@dataclass(frozen=True, eq=False)
class ImageZones:
    """Zones as a label raster aligned with the reference image: ``codes`` (H, W) int,
    ``names`` the zone of each code (``names[0]`` = "unassigned"). Pixel (x, y) = (column,
    row), origin at the centre of the top-left pixel. Build with :func:`zones_from_raster`
    (an array or a raster file without CRS) or :func:`zones_in_image` (polygons seen
    through a rendering)."""

    codes: np.ndarray
    names: tuple
    source = "image"

    @property
    def shape(self) -> tuple[int, int]:
        return self.codes.shape

    def label_pixels(self, xy) -> np.ndarray:
        """(N, 2) reference-frame px -> (N,) zone name of the nearest pixel; "unassigned"
        outside the image or for NaN."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        h, w = self.codes.shape
        with np.errstate(invalid="ignore"):
            col, row = np.rint(xy[:, 0]), np.rint(xy[:, 1])
            inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        code = np.zeros(len(xy), np.int64)
        code[inside] = self.codes[row[inside].astype(int), col[inside].astype(int)]
        return np.asarray(self.names, dtype=object)[code]

    def mask(self, *names: str) -> np.ndarray:
        """(H, W) bool: pixels in any of the zones ``names``."""
        wanted = [i for i, n in enumerate(self.names) if n in {_zone_name(x) for x in names}]
        return np.isin(self.codes, wanted)

    def labels_for(self, table: pd.DataFrame) -> np.ndarray:
        """(N,) zone of each row by its reference-frame pixel: columns x_px, y_px (velocity
        tables: start of the interval) or x, y (track tables)."""
        for cx, cy in (("x_px", "y_px"), ("x", "y")):
            if cx in table.columns and cy in table.columns:
                return self.label_pixels(table[[cx, cy]].to_numpy(float))
        raise InputError(
            "image zones need reference-frame pixels: expected columns x_px, y_px "
            f"or x, y; the table has {list(table.columns)}",
            key="zones",
        )


def _image_zones(values: np.ndarray, valid: np.ndarray, labels: dict, path=None) -> ImageZones:
    names = [UNASSIGNED]
    codes = np.zeros(values.shape, np.int16)
    for value, name in labels.items():
        zone = _zone_name(name)
        if zone not in names:
            names.append(zone)
        codes[valid & (values == value)] = names.index(zone)
    if not (codes > 0).any():
        found = np.unique(values[valid])[:10]
        raise InputError(
            f"no cell holds a label value of {sorted(labels)}; the raster holds {found.tolist()}",
            path=path,
            key="zones",
        )
    return ImageZones(codes=codes, names=tuple(names))


def zones_from_raster(
    raster, labels, *, band: int = 1, crs: str | None = None, project_crs: str = "EPSG:2056"
):
    """Zones from a raster of integer labels; ``labels`` maps cell value -> zone name
    (e.g. ``{1: "moving", 2: "stable"}``; other values and nodata are unassigned).

    - A raster file with a CRS (a GeoTIFF in any CRS, or ``crs`` given for a georeferenced
      file without one) is a map: its labelled cells become polygons -> GeoDataFrame[zone,
      geometry] in ``project_crs``, like :func:`read_zones`.
    - An (H, W) integer array, or a file without CRS and geotransform (e.g. a PNG painted
      over the reference image), is aligned with the reference image -> :class:`ImageZones`.
    """
    if not isinstance(labels, dict) or not labels:
        raise InputError("expected labels: a mapping cell value -> zone name", key="zones")
    labels = {int(k): v for k, v in labels.items()}
    if isinstance(raster, np.ndarray):
        if raster.ndim != 2:
            raise InputError(
                f"expected an (H, W) label array, got shape {raster.shape}", key="zones"
            )
        values = np.asarray(raster)
        valid = np.isfinite(values) if values.dtype.kind == "f" else np.ones(values.shape, bool)
        return _image_zones(np.where(valid, values, 0).astype(np.int64), valid, labels)

    import rasterio

    path = Path(raster)
    if not path.exists():
        raise MissingFileError("zone raster not found", path=path, key="zones")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
            with rasterio.open(path) as ds:
                if not 1 <= band <= ds.count:
                    raise InputError(f"band {band} not in 1..{ds.count}", path=path, key="zones")
                data = ds.read(band)
                valid = ds.read_masks(band) > 0
                file_crs, transform = ds.crs, ds.transform
    except rasterio.errors.RasterioIOError as exc:
        raise InputError(f"cannot read the zone raster ({exc})", path=path, key="zones") from None
    if data.dtype.kind == "f":
        valid &= np.isfinite(data)
    values = np.where(valid, data, 0).astype(np.int64)
    georeferenced = transform != Affine.identity()
    src_crs = crs or (file_crs.to_string() if file_crs is not None else None)
    if src_crs is None:
        if georeferenced:
            raise CRSError(
                "the zone raster has a geotransform but no CRS; give crs= (the "
                "map's CRS) or use a raster aligned with the reference image",
                path=path,
                key="zones",
            )
        return _image_zones(values, valid, labels, path)
    import geopandas as gpd
    import rasterio.features
    import shapely

    _image_zones(values, valid, labels, path)  # checks that some label occurs
    names, geoms = [], []
    for value, name in labels.items():
        hit = valid & (values == value)
        if not hit.any():
            continue
        parts = [
            shapely.geometry.shape(g)
            for g, _ in rasterio.features.shapes(
                hit.astype(np.uint8), mask=hit, transform=transform
            )
        ]
        names.append(_zone_name(name))
        geoms.append(shapely.unary_union(parts))
    out = gpd.GeoDataFrame({"zone": names}, geometry=geoms, crs=src_crs)
    out = out.dissolve(by="zone", sort=False).reset_index().to_crs(project_crs)
    out["geometry"] = out.geometry.make_valid()
    return out[["zone", "geometry"]].reset_index(drop=True)


def zones_in_image(xyz_map: np.ndarray, zones) -> ImageZones:
    """Polygon zones seen in the reference image -> :class:`ImageZones`: each pixel of a
    rendered XYZ map ((H, W, 3) E, N, H in the zones' CRS, NaN where empty; e.g.
    ``render(cloud, camera).xyz``) gets the zone its ground lies in (:func:`assign_zones`)."""
    h, w = xyz_map.shape[:2]
    label = assign_zones(xyz_map[..., 0], xyz_map[..., 1], zones).reshape(h, w)
    names = [UNASSIGNED] + sorted(set(map(str, zones["zone"])) - {UNASSIGNED})
    codes = np.zeros((h, w), np.int16)
    for i, name in enumerate(names[1:], start=1):
        codes[label == name] = i
    return ImageZones(codes=codes, names=tuple(names))


def label_points(table: pd.DataFrame, zones) -> np.ndarray:
    """(N,) zone name of each row of a track or velocity table -> object array.

    zones: polygons (GeoDataFrame[zone, geometry]: by the rows' E, N, project CRS),
    :class:`PointZones` (by track_id or name), :class:`ImageZones` (by reference-frame
    pixel), or None (all "unassigned")."""
    if zones is None:
        return np.full(len(table), UNASSIGNED, dtype=object)
    if hasattr(zones, "labels_for"):
        return zones.labels_for(table)
    return assign_zones(table["E"], table["N"], zones)
