"""Zones: polygons that split the view into stable ground and moving landforms.

A zone file is any OGR vector layer (GeoPackage, Shapefile, GeoJSON...) with a text field
(default ``zone``) such as ``stable`` / ``moving``; values are normalised to lower case. The
stable zone feeds the level of detection (LoD). When no file is given, :func:`derive_zones`
proposes stable / moving polygons from the tracks themselves (attribute ``derived=True``).
All geometry is in the project CRS (default EPSG:2056, metres).
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import CRSError, InputError, MissingFileError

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
        raise MissingFileError("zone file not found; expected an OGR vector layer "
                               "(e.g. GeoPackage) with polygons", path=path, key="zones.path")
    try:
        gdf = gpd.read_file(path, layer=layer)
    except Exception as exc:  # pyogrio raises DataSourceError / DataLayerError
        raise InputError(f"cannot read zones as a vector layer ({exc})", path=path,
                         key="zones.path") from None
    if gdf.crs is None:
        raise CRSError("the zone layer carries no CRS; expected polygons with a CRS "
                       f"(e.g. {project_crs})", path=path, key="zones.path")
    if field not in gdf.columns:
        raise InputError(f"field {field!r} not found; the layer has {list(gdf.columns)}; "
                         "expected a text field with values such as 'stable' / 'moving'",
                         path=path, key="zones.field")
    gdf = gdf[~(gdf.geometry.is_empty | gdf.geometry.isna())]
    gdf = gdf[gdf.geometry.geom_type.isin(["Polygon", "MultiPolygon"])]
    if gdf.empty:
        raise InputError("no polygon in the zone layer; expected Polygon / MultiPolygon "
                         "features", path=path, key="zones.path")
    out = gpd.GeoDataFrame(
        {"zone": gdf[field].astype(str).str.strip().str.lower().to_numpy()},
        geometry=gdf.geometry.to_numpy(), crs=gdf.crs).to_crs(project_crs)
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


def moving_pixels(xyz_map: np.ndarray, zones, *, step: int = 4,
                  margin_px: int | None = None) -> np.ndarray:
    """(H, W) bool: pixels of a rendered XYZ map (H, W, 3; E, N, H in the zones' CRS, NaN
    where empty) whose ground lies in a zone other than ``stable``, looked up every ``step``
    px and dilated by ``margin_px`` (default 1 % of the width, at least ``step``) for ground
    moving out of its polygon and for the lookup's coarseness."""
    import cv2

    h, w = xyz_map.shape[:2]
    xyz = xyz_map[::step, ::step]
    label = assign_zones(xyz[..., 0], xyz[..., 1], zones).reshape(xyz.shape[:2])
    moving = ((label != STABLE) & (label != UNASSIGNED)).astype(np.uint8)
    full = cv2.resize(moving, (xyz.shape[1] * step, xyz.shape[0] * step),
                      interpolation=cv2.INTER_NEAREST)[:h, :w]
    r = max(step, int(round(0.01 * w))) if margin_px is None else int(margin_px)
    return cv2.dilate(full, np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0


def zone_pixel_masks(xyz_map: np.ndarray, zones, zone: str = STABLE, *,
                     step: int = 2) -> list[np.ndarray]:
    """One (H, W) bool mask per polygon named ``zone``: the pixels of a rendered XYZ map
    (H, W, 3; E, N, H in the zones' CRS, NaN where empty) whose ground lies in that polygon
    and is labelled ``zone`` by :func:`assign_zones` (overlaps follow its precedence),
    looked up every ``step`` px. Empty list without such polygons."""
    import cv2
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
        full = cv2.resize(small, (xyz.shape[1] * step, xyz.shape[0] * step),
                          interpolation=cv2.INTER_NEAREST)[:h, :w]
        out.append(full > 0)
    return out


def _track_medians(data: pd.DataFrame) -> pd.DataFrame:
    """Per track coherent 3D velocity ``v`` (m/day) and median start position (E, N).

    With displacements (dx_m, dy_m, dz_m, dt_days) ``v`` = |sum of displacements| / sum of
    days (coherent motion accumulates, noise and back-and-forth jumps do not); otherwise the
    median of v3d_m_per_day.
    """
    if "v3d_m_per_day" not in data.columns:
        from .kinematics import displacement_intervals

        data = displacement_intervals(data)
    d = data[np.isfinite(data["v3d_m_per_day"]) & np.isfinite(data["E"]) & np.isfinite(data["N"])]
    key = "track_id" if "track_id" in d.columns else d.index
    agg = dict(v=("v3d_m_per_day", "median"), E=("E", "median"), N=("N", "median"))
    if "sigma_m" in d.columns and "dt_days" in d.columns:
        d = d.assign(sigma_v=d["sigma_m"] / d["dt_days"])
        agg["sigma_v"] = ("sigma_v", "median")
    coherent = all(c in d.columns for c in ("dx_m", "dy_m", "dz_m", "dt_days"))
    if coherent:
        agg.update(sx=("dx_m", "sum"), sy=("dy_m", "sum"), sz=("dz_m", "sum"),
                   sdt=("dt_days", "sum"))
    out = d.groupby(key).agg(**agg).reset_index(drop=True)
    if coherent:
        out["v"] = np.sqrt(out.sx ** 2 + out.sy ** 2 + out.sz ** 2) / out.sdt
        out = out.drop(columns=["sx", "sy", "sz", "sdt"])
    return out


def estimate_noise(v_track, *, k: float = 4.0, max_iter: int = 50) -> tuple[float, float]:
    """Noise level of per-track velocities (m/day) -> (noise, split), both m/day.

    The slowest population is found by one-sided clipping that starts from the slowest 20 %
    of the tracks and grows: S = {v <= median(S) + k * 1.4826 * MAD(S)} until it stops
    changing (the SD replaces a zero MAD, e.g. for quantised velocities). ``split`` is that final bound (a track above it moves); ``noise`` is the 95th
    percentile of S (the LoD-like noise level). Pure noise converges to (nearly) all tracks.
    """
    v = np.asarray(v_track, dtype=float)
    v = v[np.isfinite(v)]
    if v.size < 10:
        raise InputError(f"too few tracks ({v.size}) to derive zones; expected >= 10 tracks "
                         "with valid 3D positions", key="zones.path")
    split = float(np.percentile(v, 20))
    for _ in range(max_iter):
        S = v[v <= split]
        m = np.median(S)
        scale = 1.4826 * np.median(np.abs(S - m))
        if scale <= 0:                      # quantised values (many exact zeros)
            scale = np.std(S) if np.std(S) > 0 else np.percentile(v, 50) - m
        new = float(m + k * scale)
        new = max(new, split)              # the set only grows: convergence is monotone
        if np.isclose(new, split, rtol=1e-9, atol=0.0):
            break
        split = new
    S = v[v <= split]
    return float(np.percentile(S, 95)), split


def derive_zones(velocities_or_tracks: pd.DataFrame, *, noise_m_per_day: float | None = None,
                 cell_m: float | None = None, min_cells: int = 4, crs: str = "EPSG:2056"):
    """Propose stable / moving polygons from the tracks -> GeoDataFrame[zone, derived, ...].

    ``velocities_or_tracks``: a velocities table (v3d_m_per_day, E, N, track_id) or a
    ``tracks3d`` table (converted to consecutive-frame intervals first). Each track gets its
    coherent 3D velocity (|sum of its displacements| / days; median v3d without them); a track moves when that exceeds ``noise_m_per_day`` (default: the
    clipping bound of :func:`estimate_noise`; the column noise_m_per_day then holds the
    p95 of the slow population). The tracks' extent is cut into square cells of
    ``cell_m`` metres (default: 2x the mean point spacing); a cell is moving when at least
    half of its tracks move; moving cells are merged, closed (buffer +/- cell/2) and parts
    smaller than ``min_cells`` cells dropped. ``stable`` = convex hull of all tracks
    (buffered by cell/2) minus ``moving``; it is left out when the slow tracks move faster
    than 3x their expected error (median sigma_m / dt_days), e.g. when everything moves. Columns: zone, derived (True), noise_m_per_day,
    cell_m, n_tracks, geometry.
    """
    import geopandas as gpd
    import shapely

    med = _track_medians(velocities_or_tracks)
    if len(med) < 10:
        raise InputError(f"too few tracks ({len(med)}) to derive zones; give a zone file "
                         "with a 'stable' polygon", key="zones.path")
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
            log.warning("slowest tracks move %.4f m/day, > 3x their expected error "
                        "%.4f m/day: no stable zone derived", float(np.median(slow)), sigma_v)
    pts = shapely.points(E, N)
    hull = shapely.convex_hull(shapely.multipoints(np.column_stack([E, N])))
    if cell_m is None:
        spacing = np.sqrt(max(hull.area, 1.0) / len(med))
        cell_m = float(max(2.0 * spacing, 0.5))
    moving_flag = v > split
    ix = np.floor((E - E.min()) / cell_m).astype(np.int64)
    iy = np.floor((N - N.min()) / cell_m).astype(np.int64)
    cells = pd.DataFrame({"ix": ix, "iy": iy, "m": moving_flag}).groupby(["ix", "iy"])["m"].mean()
    boxes = [shapely.box(E.min() + i * cell_m, N.min() + j * cell_m,
                         E.min() + (i + 1) * cell_m, N.min() + (j + 1) * cell_m)
             for (i, j), frac in cells.items() if frac >= 0.5]
    area_domain = hull.buffer(cell_m / 2)
    moving = shapely.unary_union(boxes) if boxes else shapely.Polygon()
    if not moving.is_empty:
        moving = moving.buffer(cell_m / 2).buffer(-cell_m / 2)
        parts = getattr(moving, "geoms", [moving])
        parts = [p for p in parts if p.area >= min_cells * cell_m ** 2]
        moving = shapely.unary_union(parts) if parts else shapely.Polygon()
        moving = moving.intersection(area_domain)
    stable = area_domain.difference(moving) if not moving.is_empty else area_domain
    rows = []
    for name, geom in ((STABLE, stable), (MOVING, moving)):
        if geom.is_empty or (name == STABLE and not stable_possible):
            continue
        n = int(shapely.contains(geom, pts).sum())
        rows.append({"zone": name, "derived": True, "noise_m_per_day": noise,
                     "cell_m": cell_m, "n_tracks": n, "geometry": geom})
    log.info("derived zones: noise %.4f m/day, cell %.1f m, %d moving tracks of %d",
             noise, cell_m, int(moving_flag.sum()), len(med))
    if not rows:
        return gpd.GeoDataFrame({"zone": [], "derived": [], "noise_m_per_day": [],
                                 "cell_m": [], "n_tracks": []}, geometry=[], crs=crs)
    return gpd.GeoDataFrame(rows, geometry="geometry", crs=crs)


def write_zones(path, gdf, *, layer: str = "zones") -> Path:
    """Write zones as a GeoPackage layer, atomically (temp file renamed over ``path``)."""
    from .io_utils import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        gdf.to_file(tmp, layer=layer, driver="GPKG")
    return path
