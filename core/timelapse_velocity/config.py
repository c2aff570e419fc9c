"""project.toml -> a typed, validated :class:`Project` (the only reader of the config).

Every key of ARCHITECTURE §4 is accepted with its meaning there; further keys have
defaults. Validation happens once, here: unknown keys, wrong types and missing files raise
:class:`~timelapse_velocity.errors.ConfigError` naming the file, the key (``section.key``)
and what was expected. Relative paths are resolved against the folder of the project file.
Downstream code receives the frozen dataclasses below, never raw dicts.
"""
from __future__ import annotations

import dataclasses
import datetime as dt
import difflib
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError, MissingFileError

#: [kinematics] lod_ground: the LoD from tracks in ``stable`` polygons, or from all tracks
#: outside the polygons of other zones (stable and unassigned ground alike).
LOD_GROUNDS = ("stable", "outside_moving")

# ----------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class ProjectSection:
    name: str = "project"
    crs: str = "EPSG:2056"
    vertical_crs: str = "EPSG:5728"  # LN02 heights
    output_dir: Path = Path("out")


@dataclass(frozen=True)
class ImagesSection:
    dir: Path = Path("images")
    pattern: str = "*.jpg"
    timestamp: str = "filename"  # "filename" | "exif"
    filename_time_format: str = "m%y%m%d%H%M%S"
    timezone: str = "Europe/Zurich"
    every: dt.timedelta | None = None
    time_of_day: dt.time | None = None
    start: dt.datetime | None = None
    end: dt.datetime | None = None
    reference: str | None = None  # file stem of the reference frame; default: first usable
    mask: Path | None = None  # image mask (white = usable) in reference-frame pixels
    banner_rows: int | None = None  # rows of burnt-in text at the top; None = detect


@dataclass(frozen=True)
class CameraSection:
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    azimuth_deg: float = 0.0
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    focal_length_mm: float | None = None
    pixel_size_um: float | None = None
    focal_px: float | None = None
    principal_point: tuple[float, float] | None = None
    distortion: str = "auto"  # "none" | "auto" | "k1k2p1p2k3"
    distortion_coefficients: tuple[float, ...] | None = None  # known k1 k2 p1 p2 k3
    crs: str | None = None  # CRS of `position` when not the project CRS
    file: Path | None = None  # a known camera (camera.json): registration is skipped

    def focal_pixels(self) -> float:
        """Approximate focal length in pixels."""
        if self.focal_px is not None:
            return self.focal_px
        return self.focal_length_mm * 1000.0 / self.pixel_size_um


@dataclass(frozen=True)
class PointcloudSection:
    path: Path | None = None
    dem: Path | None = None
    orthophoto: Path | None = None
    crs: str | None = None
    colour: str = "rgb"  # "rgb" | "intensity"
    max_points: int = 30_000_000  # seeded random subsample above this many points


@dataclass(frozen=True)
class RegistrationSection:
    matcher: str = "lightglue"  # "lightglue" | "sift" | "xfeat"
    iterations: int = 3
    max_assign_px: float = 2.5
    max_reprojection_px: float = 2.0
    min_inliers: int = 30
    # acceptance: a camera whose spatially held-out reprojection error (median, px) is larger
    # is refused; one whose held-out median / 95th percentile is larger than warn_... is
    # kept with a warning
    max_heldout_px: float = 2.0
    warn_heldout_median_px: float = 0.5
    warn_heldout_p95_px: float = 3.0
    gcps: Path | None = None  # CSV id, x_px, y_px, E, N, H
    gcps_crs: str | None = None
    per_frame: bool = False


@dataclass(frozen=True)
class TrackingSection:
    method: str = "klt"  # "klt" | "pips2"
    grid_points: int = 2000
    stable_points: int = 300  # extra queries per stable polygon (0: none)
    batch_frames: int = 19
    batch_overlap: int = 1
    points: Path | None = None  # CSV id, x, y in reference-frame pixels
    patch: int = 5
    checkpoint: Path | None = None  # PIPs++ model-*.pth
    device: str = "auto"
    shift_correction: bool = True


@dataclass(frozen=True)
class ZonesSection:
    path: Path | None = None
    field: str = "zone"
    layer: str | None = None


@dataclass(frozen=True)
class SurveySource:
    path: Path
    crs: str
    columns: dict[str, str] = field(default_factory=dict)
    source: str | None = None  # default source label when the file has no source column
    time_format: str | None = None
    dayfirst: bool | None = None  # None: guessed from the dates
    timezone: str | None = None  # of naive survey times; default images.timezone


@dataclass(frozen=True)
class ReferenceSource:
    """A velocity-only reference series (``[[validation.reference]]``): a time or interval
    and a velocity per row, compared with the image velocities of ``zone`` or of the grid
    tracks within ``radius_m`` of ``position`` (E, N, project CRS); see reference_series."""

    path: Path
    name: str | None = None  # series label; default the file's point_id column or stem
    zone: str | None = None
    position: tuple[float, float] | None = None
    radius_m: float = 20.0
    component: str = "3d"  # "3d" | "horizontal"
    units: str = "m/day"
    columns: dict[str, str] = field(default_factory=dict)
    time_format: str | None = None
    dayfirst: bool | None = None
    timezone: str | None = None  # of naive times; default images.timezone


@dataclass(frozen=True)
class ValidationSection:
    path: Path | None = None
    crs: str | None = None
    columns: dict[str, str] = field(default_factory=dict)
    source: str | None = None
    time_format: str | None = None
    dayfirst: bool | None = None  # None: guessed from the dates
    timezone: str | None = None
    tolerance_days: float = 3.5
    match: str = "nearest"  # "nearest" | "interpolate"
    extra: tuple[SurveySource, ...] = ()
    reference: tuple[ReferenceSource, ...] = ()

    def sources(self) -> list[SurveySource]:
        """All survey files: the main one (if any) and the extra ones."""
        out = []
        if self.path is not None:
            out.append(SurveySource(self.path, self.crs, dict(self.columns), self.source,
                                    self.time_format, self.dayfirst, self.timezone))
        return out + list(self.extra)


@dataclass(frozen=True)
class KinematicsSection:
    lod_rule: str = "p95"  # "p95" | "mean2sd" | "mad" | "mean"
    lod_k: float = 2.0
    outlier_rule: str | None = None  # None | "iqr25" | "iqr10"
    lod_ground: str = "stable"  # "stable" | "outside_moving"


@dataclass(frozen=True)
class ExportSection:
    raster_resolution_m: float = 2.0
    monthly_rasters: bool = True
    laz: bool = True
    figures: bool = True
    report: bool = True
    text_tracks: bool = True  # <stem>_raw_points<k>.txt like the original workflow
    postgis: str | None = None  # postgresql://user@host:port/db
    postgis_schema: str | None = None  # default: tlv_<project>_<run>


@dataclass(frozen=True)
class ComputeSection:
    scheduler: str | None = None  # "tcp://host:8786" for a dask.distributed cluster
    workers: int = 1
    threads: int = 0              # batches at once in this process (workers = 1); 0: cores


@dataclass(frozen=True)
class Project:
    """A validated project. ``path`` is the project file; ``root`` its folder."""

    path: Path
    root: Path
    project: ProjectSection
    images: ImagesSection
    camera: CameraSection
    pointcloud: PointcloudSection
    registration: RegistrationSection
    tracking: TrackingSection
    zones: ZonesSection
    validation: ValidationSection
    kinematics: KinematicsSection
    export: ExportSection
    compute: ComputeSection

    @property
    def output_dir(self) -> Path:
        return self.project.output_dir

    @property
    def image_plane(self) -> bool:
        """True without a point cloud and without a DEM: results in image pixels only
        (pixel tracks and px/day), no registration, back-projection or validation."""
        return self.pointcloud.path is None and self.pointcloud.dem is None

    @property
    def work_dir(self) -> Path:
        return self.project.output_dir / "work"

    def section_dict(self, name: str) -> dict:
        """A JSON-friendly dict of one section (for stage fingerprints)."""
        return _jsonable(dataclasses.asdict(getattr(self, name)))


def _jsonable(o):
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (Path, dt.date, dt.time, dt.timedelta)):
        return str(o)
    return o


# ----------------------------------------------------------------------------- parsing


class _Reader:
    """Typed access to one TOML table, recording which keys were used."""

    def __init__(self, file: Path, section: str, table: dict, root: Path):
        self.file, self.section, self.table, self.root = file, section, table, root
        self.used: set[str] = set()

    def err(self, key: str, msg: str) -> ConfigError:
        return ConfigError(msg, path=self.file, key=f"{self.section}.{key}")

    def has(self, key):
        return key in self.table

    def raw(self, key, default=None):
        self.used.add(key)
        return self.table.get(key, default)

    def str(self, key, default=None, choices=None):
        v = self.raw(key, default)
        if v is None:
            return None
        if not isinstance(v, str):
            raise self.err(key, f"expected a string, got {type(v).__name__} {v!r}")
        if choices is not None and v not in choices:
            raise self.err(key, f"expected one of {', '.join(map(repr, choices))}, got {v!r}")
        return v

    def number(self, key, default=None, *, positive=False, minimum=None, integer=False):
        v = self.raw(key, default)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.err(key, f"expected a number, got {type(v).__name__} {v!r}")
        if integer and not float(v).is_integer():
            raise self.err(key, f"expected an integer, got {v!r}")
        if positive and v <= 0:
            raise self.err(key, f"expected a positive number, got {v!r}")
        if minimum is not None and v < minimum:
            raise self.err(key, f"expected a number >= {minimum}, got {v!r}")
        return int(v) if integer else float(v)

    def bool(self, key, default=None):
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise self.err(key, f"expected true or false, got {v!r}")
        return v

    def vector(self, key, n, default=None):
        v = self.raw(key, default)
        if v is None:
            return None
        if (not isinstance(v, (list, tuple)) or len(v) != n
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
            raise self.err(key, f"expected a list of {n} numbers, got {v!r}")
        return tuple(float(x) for x in v)

    def path(self, key, default=None, *, must_exist=True, kind="file"):
        v = self.raw(key, default)
        if v is None:
            return None
        if isinstance(v, Path):
            p = v
        elif isinstance(v, str) and v.strip():
            p = Path(v).expanduser()
        else:
            raise self.err(key, f"expected a path string, got {v!r}")
        if not p.is_absolute():
            p = self.root / p
        if must_exist:
            ok = p.is_dir() if kind == "dir" else p.is_file()
            if not ok:
                what = "folder" if kind == "dir" else "file"
                raise MissingFileError(f"{what} not found: {p}", path=self.file,
                                       key=f"{self.section}.{key}")
        return p

    def mapping(self, key):
        v = self.raw(key, {})
        if not isinstance(v, dict) or not all(isinstance(x, str) for x in v.values()):
            raise self.err(key, f"expected a table of column names (strings), got {v!r}")
        return dict(v)

    def finish(self):
        unknown = set(self.table) - self.used
        for key in sorted(unknown):
            close = difflib.get_close_matches(key, sorted(self.used), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise self.err(key, f"unknown key{hint}; see docs/configuration.md for the keys")


_PERIOD = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([smhDW])\s*$")
_PERIOD_UNITS = {"s": "seconds", "m": "minutes", "h": "hours", "D": "days", "W": "weeks"}


def parse_period(text: str) -> dt.timedelta:
    """"7D" -> 7 days; units s, m (minutes), h, D, W."""
    m = _PERIOD.match(text or "")
    if not m:
        raise ValueError(f"expected a period like '7D', '12h', '1W', got {text!r}")
    return dt.timedelta(**{_PERIOD_UNITS[m.group(2)]: float(m.group(1))})


def _time_of_day(r: _Reader, key):
    v = r.raw(key)
    if v is None:
        return None
    if isinstance(v, dt.time):
        return v
    if isinstance(v, str):
        try:
            return dt.time.fromisoformat(v.strip())
        except ValueError:
            pass
    raise r.err(key, f"expected a time of day like \"12:00\", got {v!r}")


def _datetime(r: _Reader, key, *, end=False):
    v = r.raw(key)
    if v is None:
        return None
    if isinstance(v, dt.datetime):
        return v
    if isinstance(v, dt.date):
        return dt.datetime.combine(v, dt.time.max if end else dt.time.min)
    if isinstance(v, str):
        try:
            d = dt.datetime.fromisoformat(v.strip())
            if end and len(v.strip()) == 10:
                d = dt.datetime.combine(d.date(), dt.time.max)
            return d
        except ValueError:
            pass
    raise r.err(key, f"expected a date like 2022-06-06 or a date-time, got {v!r}")


def _timezone(r: _Reader, key, default):
    tz = r.str(key, default)
    if tz is None:
        return None
    try:
        import zoneinfo

        zoneinfo.ZoneInfo(tz)
    except Exception:
        raise r.err(key, f"unknown time zone {tz!r}; expected an IANA name like "
                    "\"Europe/Zurich\" or \"UTC\"") from None
    return tz


def _crs_text(r: _Reader, key, default=None, required=False):
    v = r.str(key, default)
    if v is None:
        if required:
            raise r.err(key, "a CRS is required (e.g. \"EPSG:2056\")")
        return None
    from .crs import get_crs

    get_crs(v, path=r.file, key=f"{r.section}.{key}")
    return v


def _dayfirst(r: _Reader):
    """``dayfirst``: true / false, or None (absent: guessed from the dates)."""
    return r.bool("dayfirst") if r.has("dayfirst") else None


def _survey_source(file, root, section, table) -> SurveySource:
    r = _Reader(file, section, table, root)
    src = SurveySource(
        path=r.path("path"), crs=_crs_text(r, "crs", required=True),
        columns=r.mapping("columns"), source=r.str("source"),
        time_format=r.str("time_format"), dayfirst=_dayfirst(r),
        timezone=_timezone(r, "timezone", None))
    if src.path is None:
        raise r.err("path", "expected the path of a survey file")
    r.finish()
    return src


def _reference_source(file, root, section, table) -> ReferenceSource:
    from .reference_series import COMPONENTS, VELOCITY_UNITS

    r = _Reader(file, section, table, root)
    pos = r.vector("position", 2)
    src = ReferenceSource(
        path=r.path("path"), name=r.str("name"), zone=r.str("zone"), position=pos,
        radius_m=r.number("radius_m", 20.0, positive=True),
        component=r.str("component", "3d", choices=tuple(COMPONENTS)),
        units=r.str("units", "m/day", choices=tuple(VELOCITY_UNITS)),
        columns=r.mapping("columns"), time_format=r.str("time_format"),
        dayfirst=_dayfirst(r), timezone=_timezone(r, "timezone", None))
    if src.path is None:
        raise r.err("path", "expected the path of a reference series file")
    if src.zone is not None and src.position is not None:
        raise r.err("position", "give zone or position, not both")
    r.finish()
    return src


_SECTIONS = ("project", "images", "camera", "pointcloud", "registration", "tracking", "zones",
             "validation", "kinematics", "export", "compute")


def load_project(path, *, check_files: bool = True) -> Project:
    """Read and validate ``project.toml`` -> :class:`Project`.

    ``check_files=False`` skips existence checks of referenced files (used by tools that
    only inspect a project).
    """
    file = Path(path).expanduser().resolve()
    if not file.is_file():
        raise MissingFileError("project file not found", path=file)
    try:
        data = tomllib.loads(file.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", path=file) from None
    except UnicodeDecodeError:
        raise ConfigError("not a UTF-8 text file", path=file) from None
    root = file.parent
    for key in data:
        if key not in _SECTIONS:
            close = difflib.get_close_matches(key, _SECTIONS, n=1)
            hint = f" (did you mean [{close[0]}]?)" if close else ""
            raise ConfigError(f"unknown section [{key}]{hint}", path=file, key=key)
        if not isinstance(data[key], dict):
            raise ConfigError("expected a table (section)", path=file, key=key)
    ce = check_files

    def reader(name):
        return _Reader(file, name, data.get(name, {}), root)

    # [project]
    r = reader("project")
    proj = ProjectSection(
        name=r.str("name", file.parent.name or "project"),
        crs=_crs_text(r, "crs", "EPSG:2056"),
        vertical_crs=_crs_text(r, "vertical_crs", "EPSG:5728"),
        output_dir=r.path("output_dir", "out", must_exist=False))
    r.finish()

    # [images]
    r = reader("images")
    every = r.str("every")
    try:
        every_td = parse_period(every) if every else None
    except ValueError as exc:
        raise r.err("every", str(exc)) from None
    tz = _timezone(r, "timezone", "Europe/Zurich")
    fmt = r.str("filename_time_format", "m%y%m%d%H%M%S")
    if "%" not in fmt:
        raise r.err("filename_time_format", f"expected a strptime format with % codes, got {fmt!r}")
    images = ImagesSection(
        dir=r.path("dir", "images", must_exist=ce, kind="dir"),
        pattern=r.str("pattern", "*.jpg"),
        timestamp=r.str("timestamp", "filename", choices=("filename", "exif")),
        filename_time_format=fmt, timezone=tz, every=every_td,
        time_of_day=_time_of_day(r, "time_of_day"),
        start=_datetime(r, "start"), end=_datetime(r, "end", end=True),
        reference=r.str("reference"),
        mask=r.path("mask", must_exist=ce),
        banner_rows=r.number("banner_rows", integer=True, minimum=0))
    r.finish()
    if images.start and images.end and images.end < images.start:
        raise ConfigError("end is before start", path=file, key="images.end")

    # [camera]
    r = reader("camera")
    pc_table = data.get("pointcloud", {})
    geometry = bool(pc_table.get("path") or pc_table.get("dem"))
    camera_file = r.path("file", must_exist=ce)
    pose_needed = geometry and camera_file is None  # registration needs a starting camera
    if pose_needed and not r.has("position"):
        raise r.err("position", "the approximate camera position [E, N, H] is required "
                    "(or a known camera: file = \"camera.json\")")
    cam = CameraSection(
        position=r.vector("position", 3, (0.0, 0.0, 0.0)),
        azimuth_deg=r.number("azimuth_deg", 0.0),
        pitch_deg=r.number("pitch_deg", 0.0),
        roll_deg=r.number("roll_deg", 0.0),
        focal_length_mm=r.number("focal_length_mm", positive=True),
        pixel_size_um=r.number("pixel_size_um", positive=True),
        focal_px=r.number("focal_px", positive=True),
        principal_point=r.vector("principal_point", 2),
        distortion=r.str("distortion", "auto", choices=("none", "auto", "k1k2p1p2k3")),
        distortion_coefficients=r.vector("distortion_coefficients", 5),
        crs=_crs_text(r, "crs"), file=camera_file)
    if pose_needed and cam.focal_px is None and (cam.focal_length_mm is None
                                                 or cam.pixel_size_um is None):
        raise r.err("focal_length_mm", "give focal_px, or focal_length_mm and pixel_size_um")
    r.finish()

    # [pointcloud]
    r = reader("pointcloud")
    pc = PointcloudSection(
        path=r.path("path", must_exist=ce), dem=r.path("dem", must_exist=ce),
        orthophoto=r.path("orthophoto", must_exist=ce), crs=_crs_text(r, "crs"),
        colour=r.str("colour", "rgb", choices=("rgb", "intensity")),
        max_points=r.number("max_points", 30_000_000, integer=True, positive=True))
    if "pointcloud" in data and pc.path is None and pc.dem is None:
        raise r.err("path", "give a LAS/LAZ point cloud (path) or a DEM (dem) + orthophoto; "
                    "leave out [pointcloud] for results in image coordinates only")
    if pc.dem is not None and pc.orthophoto is None:
        raise r.err("orthophoto", "a DEM needs an orthophoto GeoTIFF for the colours")
    r.finish()

    # [registration]
    r = reader("registration")
    reg = RegistrationSection(
        matcher=r.str("matcher", "lightglue", choices=("lightglue", "sift", "xfeat")),
        iterations=r.number("iterations", 3, integer=True, minimum=1),
        max_assign_px=r.number("max_assign_px", 2.5, positive=True),
        max_reprojection_px=r.number("max_reprojection_px", 2.0, positive=True),
        min_inliers=r.number("min_inliers", 30, integer=True, minimum=6),
        max_heldout_px=r.number("max_heldout_px", RegistrationSection.max_heldout_px,
                                positive=True),
        warn_heldout_median_px=r.number("warn_heldout_median_px",
                                        RegistrationSection.warn_heldout_median_px,
                                        positive=True),
        warn_heldout_p95_px=r.number("warn_heldout_p95_px",
                                     RegistrationSection.warn_heldout_p95_px, positive=True),
        gcps=r.path("gcps", must_exist=ce), gcps_crs=_crs_text(r, "gcps_crs"),
        per_frame=r.bool("per_frame", False))
    if reg.per_frame:
        raise r.err("per_frame", "per-frame registration is not available in this version; "
                    "use the homography stabilisation (per_frame = false)")
    r.finish()

    # [tracking]
    r = reader("tracking")
    trk = TrackingSection(
        method=r.str("method", "klt", choices=("klt", "pips2")),
        grid_points=r.number("grid_points", 2000, integer=True, minimum=0),
        stable_points=r.number("stable_points", 300, integer=True, minimum=0),
        batch_frames=r.number("batch_frames", 19, integer=True, minimum=2),
        batch_overlap=r.number("batch_overlap", 1, integer=True, minimum=0),
        points=r.path("points", must_exist=ce),
        patch=r.number("patch", 5, integer=True, minimum=1),
        checkpoint=r.path("checkpoint", must_exist=False),
        device=r.str("device", "auto"),
        shift_correction=r.bool("shift_correction", True))
    if trk.patch % 2 == 0:
        raise r.err("patch", f"expected an odd patch size (e.g. 5), got {trk.patch}")
    if trk.batch_overlap >= trk.batch_frames:
        raise r.err("batch_overlap", "must be smaller than tracking.batch_frames")
    if trk.method == "pips2" and trk.checkpoint is None:
        raise r.err("checkpoint", "method \"pips2\" needs the PIPs++ checkpoint (model-*.pth)")
    r.finish()

    # [zones]
    r = reader("zones")
    zon = ZonesSection(path=r.path("path", must_exist=ce), field=r.str("field", "zone"),
                       layer=r.str("layer"))
    r.finish()

    # [validation]
    r = reader("validation")
    extra_raw = r.raw("extra", [])
    if not isinstance(extra_raw, list) or not all(isinstance(t, dict) for t in extra_raw):
        raise r.err("extra", "expected [[validation.extra]] tables with path and crs")
    extra = tuple(_survey_source(file, root, f"validation.extra[{i}]", t)
                  for i, t in enumerate(extra_raw))
    ref_raw = r.raw("reference", [])
    if not isinstance(ref_raw, list) or not all(isinstance(t, dict) for t in ref_raw):
        raise r.err("reference", "expected [[validation.reference]] tables with a path")
    reference = tuple(_reference_source(file, root, f"validation.reference[{i}]", t)
                      for i, t in enumerate(ref_raw))
    val = ValidationSection(
        path=r.path("path", must_exist=ce), crs=_crs_text(r, "crs"),
        columns=r.mapping("columns"), source=r.str("source"),
        time_format=r.str("time_format"), dayfirst=_dayfirst(r),
        timezone=_timezone(r, "timezone", None),
        tolerance_days=r.number("tolerance_days", 3.5, positive=True),
        match=r.str("match", "nearest", choices=("nearest", "interpolate")), extra=extra,
        reference=reference)
    if val.path is not None and val.crs is None:
        raise r.err("crs", "the survey file's CRS is required (e.g. \"EPSG:21781\" for LV03)")
    r.finish()

    # [kinematics]
    r = reader("kinematics")
    kin = KinematicsSection(
        lod_rule=r.str("lod_rule", "p95", choices=("p95", "mean2sd", "mad", "mean")),
        lod_k=r.number("lod_k", 2.0, positive=True),
        outlier_rule=r.str("outlier_rule", None, choices=("iqr25", "iqr10")),
        lod_ground=r.str("lod_ground", "stable", choices=LOD_GROUNDS))
    r.finish()

    # [export]
    r = reader("export")
    exp = ExportSection(
        raster_resolution_m=r.number("raster_resolution_m", 2.0, positive=True),
        monthly_rasters=r.bool("monthly_rasters", True), laz=r.bool("laz", True),
        figures=r.bool("figures", True), report=r.bool("report", True),
        text_tracks=r.bool("text_tracks", True), postgis=r.str("postgis"),
        postgis_schema=r.str("postgis_schema"))
    r.finish()

    # [compute]
    r = reader("compute")
    cmp_ = ComputeSection(scheduler=r.str("scheduler"),
                          workers=r.number("workers", 1, integer=True, minimum=1),
                          threads=r.number("threads", 0, integer=True, minimum=0))
    if cmp_.scheduler and "://" not in cmp_.scheduler:
        raise r.err("scheduler", "expected a dask.distributed scheduler address such as "
                    "\"tcp://host:8786\"")
    r.finish()

    return Project(file, root, proj, images, cam, pc, reg, trk, zon, val, kin, exp, cmp_)


def replace(project: Project, section: str, **changes: Any) -> Project:
    """A copy of ``project`` with some keys of one section changed (for tools and tests)."""
    new_section = dataclasses.replace(getattr(project, section), **changes)
    return dataclasses.replace(project, **{section: new_section})
