"""Coordinate reference systems: the project CRS (LV95), transforms from input CRSs, Swiss grids.

All transforms use ``always_xy=True``: (E, N[, H]) / (lon, lat) order, whatever the CRS
axis order says. LV03 (EPSG:21781) -> LV95 (EPSG:2056) uses the CHENyx06 NTv2 grid when it
can be found (Debian's ``proj-data`` ships it as ``CHENYX06a.gsb``; PROJ looks for
``CHENyx06a.gsb``), and otherwise falls back to the ~1 m Helmert path with a warning.
"""

from __future__ import annotations

import logging
import os
import shutil
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pyproj.datadir
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError as PyprojCRSError
from pyproj.transformer import TransformerGroup

from .errors import CRSError

log = logging.getLogger(__name__)

#: Debian / user file name -> name PROJ expects.
SWISS_GRID_NAMES = {
    "CHENYX06a.gsb": "CHENyx06a.gsb",
    "CHENYX06_etrs.gsb": "CHENyx06_ETRS.gsb",
}
GRID_SEARCH_DIRS = ("/usr/share/proj", "/usr/local/share/proj")

_state = {"grid_dir": None, "checked": False}


class GridFallbackWarning(UserWarning):
    """A transformation ran without its high-accuracy grid."""


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "timelapse-velocity" / "proj"


def ensure_swiss_grids(extra_dirs=()) -> Path | None:
    """Make the CHENyx06 grids visible to PROJ; return the folder used, or None.

    Looks in ``extra_dirs``, ``$TLV_GRID_DIR`` and Debian's proj-data folders for the grid
    files (either spelling), links them under the names PROJ expects into a cache folder and
    appends that folder to pyproj's data directories. Idempotent.
    """
    if _state["grid_dir"] is not None and not extra_dirs:
        return _state["grid_dir"]
    dirs = [Path(d) for d in extra_dirs]
    if os.environ.get("TLV_GRID_DIR"):
        dirs.append(Path(os.environ["TLV_GRID_DIR"]))
    dirs += [Path(d) for d in GRID_SEARCH_DIRS]
    target = _cache_dir()
    found = False
    for d in dirs:
        for src_name, proj_name in SWISS_GRID_NAMES.items():
            for candidate in (d / src_name, d / proj_name):
                if candidate.is_file():
                    target.mkdir(parents=True, exist_ok=True)
                    link = target / proj_name
                    if not link.exists():
                        try:
                            link.symlink_to(candidate.resolve())
                        except OSError:
                            shutil.copyfile(candidate, link)
                    found = True
                    break
    _state["checked"] = True
    if not found and not (target / "CHENyx06a.gsb").exists():
        return None
    pyproj.datadir.append_data_dir(str(target))
    _clear_caches()
    _state["grid_dir"] = target
    return target


def _clear_caches():
    transformer.cache_clear()


def get_crs(text, *, path=None, key: str | None = None):
    """Parse a CRS given as text (``"EPSG:2056"``, WKT, PROJ string) -> ``pyproj.CRS``.

    Raises CRSError naming the file and key when the CRS is missing or unknown.
    """
    if text is None or (isinstance(text, str) and not text.strip()):
        raise CRSError('a CRS is required (e.g. "EPSG:2056"); none was given', path=path, key=key)
    try:
        return CRS.from_user_input(text)
    except PyprojCRSError as exc:
        raise CRSError(
            f'unknown CRS {str(text)[:80]!r}: expected e.g. "EPSG:2056" or "EPSG:21781" ({exc})',
            path=path,
            key=key,
        ) from None


@dataclass(frozen=True)
class TransformInfo:
    """A ready transformer and what it does: description, accuracy (m, -1 unknown), grid use."""

    transformer: object
    description: str
    accuracy_m: float
    used_grid: bool
    fallback: bool


def _grid_names(tr) -> list[str]:
    names = []
    for op in getattr(tr, "operations", None) or [tr]:
        for g in getattr(op, "grids", []) or []:
            names.append(g.short_name)
    return names


#: accuracy (m) stated for the LV03 <-> LV95 path without the CHENyx06 grid (PROJ gives
#: none): its ballpark offset is 0.1-0.93 m off the grid result over Switzerland.
FALLBACK_ACCURACY_M = 1.0


def _is_swiss_pair(s, d) -> bool:
    def codes(c):
        return {c.to_epsg()} | {x.to_epsg() for x in (c.sub_crs_list or [])}

    return (
        bool(codes(s) & {21781, 4149})
        and bool(codes(d) & {2056, 4150})
        or bool(codes(d) & {21781, 4149})
        and bool(codes(s) & {2056, 4150})
    )


@lru_cache(maxsize=64)
def transformer(src: str, dst: str) -> TransformInfo:
    """Best available transformer ``src`` -> ``dst`` (always_xy), with its description.

    For LV03 <-> LV95 the CHENyx06 grid is required for cm accuracy; without it the
    Helmert fallback (~1 m) is used and a GridFallbackWarning is issued.
    """
    if not _state["checked"]:
        ensure_swiss_grids()
    s, d = CRS.from_user_input(src), CRS.from_user_input(dst)
    with warnings.catch_warnings():
        # pyproj's "Best transformation is not available" is replaced by ours below
        warnings.filterwarnings("ignore", message="Best transformation is not available")
        group = TransformerGroup(s, d, always_xy=True)
    best = None
    for tr in group.transformers:
        best = tr
        break
    fallback = False
    if best is None:
        best = Transformer.from_crs(s, d, always_xy=True)
    if group.unavailable_operations:
        first_unavail = group.unavailable_operations[0]
        acc_u = first_unavail.accuracy if first_unavail.accuracy is not None else -1
        acc_b = best.accuracy if best.accuracy is not None else -1
        if acc_u >= 0 and (acc_b < 0 or acc_u < acc_b):
            fallback = True
            acc_text = (
                f"{acc_b} m"
                if acc_b >= 0
                else f"about {FALLBACK_ACCURACY_M:g} m (CH1903 -> CH1903+ ballpark offset; "
                "0.1-0.93 m off the grid across Switzerland)"
                if _is_swiss_pair(s, d)
                else "unknown accuracy"
            )
            warnings.warn(
                f"transformation {s.to_string()} -> {d.to_string()} runs without its grid "
                f"({first_unavail.name}); using '{best.description}' with {acc_text} "
                f"instead of {acc_u} m. Install "
                "Debian's proj-data (CHENYX06a.gsb) or set TLV_GRID_DIR.",
                GridFallbackWarning,
                stacklevel=2,
            )
    grids = _grid_names(best)
    acc = best.accuracy if best.accuracy is not None else -1.0
    return TransformInfo(best, best.description, float(acc), bool(grids), fallback)


def transform_xyz(xyz, src: str, dst: str) -> np.ndarray:
    """(N, 3) or (N, 2) coordinates from ``src`` to ``dst`` (always_xy) -> same shape."""
    xyz = np.asarray(xyz, dtype=np.float64)
    if str(src) == str(dst):
        return xyz.copy()
    info = transformer(str(src), str(dst))
    if xyz.shape[-1] == 2:
        x, y = info.transformer.transform(xyz[..., 0], xyz[..., 1])
        return np.stack([x, y], axis=-1)
    x, y, z = info.transformer.transform(xyz[..., 0], xyz[..., 1], xyz[..., 2])
    return np.stack([x, y, z], axis=-1)


#: Height systems met in Swiss data: EPSG code -> description.
HEIGHT_SYSTEMS = {
    "EPSG:5728": "LN02 levelling heights (Swiss, 'Landesnivellement 1902'), the default with LV95",
    "EPSG:5729": "LHN95 orthometric heights (Swiss national height network 1995)",
    "ellipsoidal": "ellipsoidal heights on the CRS ellipsoid (Bessel 1841 for CH1903/CH1903+, "
    "GRS80 for ETRS89/WGS84 GNSS); differ from LN02 by ~50 m in the Alps",
}


def height_system(crs_text) -> str:
    """Describe the vertical datum of a CRS given as text -> one line.

    A compound CRS (e.g. ``"EPSG:2056+5728"``) names its vertical part; a 2D projected CRS
    such as EPSG:2056 carries no height system, so heights are taken as LN02 (EPSG:5728) by
    project convention; a 3D geographic CRS (e.g. EPSG:4979) is ellipsoidal.
    """
    crs = get_crs(crs_text)
    for sub in crs.sub_crs_list or []:
        if sub.is_vertical:
            code = sub.to_epsg()
            key = f"EPSG:{code}" if code else None
            return HEIGHT_SYSTEMS.get(key, f"vertical CRS {sub.name}")
    if crs.is_vertical:
        code = crs.to_epsg()
        return HEIGHT_SYSTEMS.get(f"EPSG:{code}", f"vertical CRS {crs.name}")
    if len(crs.axis_info) == 3 and crs.is_geographic:
        return HEIGHT_SYSTEMS["ellipsoidal"]
    return HEIGHT_SYSTEMS["EPSG:5728"] + " (assumed: the CRS is 2D)"


@contextmanager
def hidden_swiss_grids():
    """Context manager: make PROJ lose the CHENyx06 grids (to exercise the fallback path).

    Inside, pyproj's data directories exclude every folder holding a CHENyx06 grid and the
    transformer cache is cleared; on exit the previous directories and state come back.
    For tests and for comparing grid vs Helmert results.
    """
    old_dirs = pyproj.datadir.get_data_dir()
    old_state = dict(_state)

    def has_grid(d):
        return any((Path(d) / n).is_file() for pair in SWISS_GRID_NAMES.items() for n in pair)

    keep = [d for d in old_dirs.split(os.pathsep) if d and not has_grid(d)]
    if not keep:
        raise RuntimeError(
            f"cannot hide the Swiss grids: every PROJ data folder holds them ({old_dirs})"
        )
    pyproj.datadir.set_data_dir(os.pathsep.join(keep))
    _state.update(grid_dir=None, checked=True)
    _clear_caches()
    try:
        yield
    finally:
        pyproj.datadir.set_data_dir(old_dirs)
        _state.clear()
        _state.update(old_state)
        _clear_caches()


def describe_transforms(src_list, dst: str) -> list[dict]:
    """What each input CRS -> project CRS transformation does, for the run log and report.

    src_list: CRS texts (duplicates and None ignored; e.g. the CRSs of the point cloud,
    zones, survey sources, GCPs); dst: the project CRS. -> one dict per distinct source:
    ``{"src", "dst", "description", "accuracy_m" (-1 unknown, 0 identity; the LV03 fallback
    states FALLBACK_ACCURACY_M = 1 m), "used_grid"
    (bool), "grids" (list of grid file names), "fallback" (bool: ran without its grid),
    "operation"}`` where operation is ``"identity"``, ``"grid"``, ``"fallback"`` or
    ``"transform"``. A fallback also raises the GridFallbackWarning of :func:`transformer`.
    """
    out, seen = [], set()
    dst_crs = get_crs(dst, key="project.crs")
    for src in src_list:
        if src is None or str(src) in seen:
            continue
        seen.add(str(src))
        s = get_crs(src)
        if s.equals(dst_crs):
            out.append(
                {
                    "src": str(src),
                    "dst": str(dst),
                    "description": "identity (same CRS)",
                    "accuracy_m": 0.0,
                    "used_grid": False,
                    "grids": [],
                    "fallback": False,
                    "operation": "identity",
                }
            )
            continue
        info = transformer(str(src), str(dst))
        grids = _grid_names(info.transformer)
        op = "fallback" if info.fallback else ("grid" if info.used_grid else "transform")
        acc = info.accuracy_m
        if info.fallback and acc < 0 and _is_swiss_pair(s, dst_crs):
            acc = FALLBACK_ACCURACY_M
        out.append(
            {
                "src": str(src),
                "dst": str(dst),
                "description": info.description,
                "accuracy_m": acc,
                "used_grid": info.used_grid,
                "grids": grids,
                "fallback": info.fallback,
                "operation": op,
            }
        )
    return out
