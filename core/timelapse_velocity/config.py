"""project.toml -> a typed, validated :class:`Project` (the only reader of the config).

Every key of docs/configuration.md is a field of one of the section dataclasses below, which
declares it once: its type, its default and, where it has them, its choices and limits
(:func:`~timelapse_velocity.schema.setting`; choice lists come from the domain modules that
use them, e.g. the matchers from ``matching.METHODS``, the tracking methods from the tracker
registry). Validation happens once, here, generically from those declarations: unknown keys,
wrong types, values out of range or not among the choices, and missing files raise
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
import types
import typing
import zoneinfo
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError, InputError, MissingFileError
from .registration_options import CAMERA_DISTORTION, RegistrationOptions
from .schema import (
    choice_problem,
    declared,
    default_of,
    limit_problem,
    same_as,
    setting,
)
from .tracking.klt_options import KLTOptions
from .tracking.pips2_options import Pips2Options
from .velocity_options import VelocityOptions

# ----------------------------------------------------------------------------- sections
# setting() hints for the reader: kind "crs" (a CRS name), "timezone" (an IANA zone),
# "strptime" (a format with % codes), "dir" (a Path that is a folder); exists=False: a Path
# that need not exist; end_of_day: a date means its last instant; length: numbers in a list;
# required: the message when the key is missing; tables: what [[section.key]] tables hold.


@dataclass(frozen=True)
class ProjectSection:
    name: str = "project"  # default: the name of the project file's folder
    crs: str = setting("EPSG:2056", kind="crs")
    vertical_crs: str = setting("EPSG:5728", kind="crs")  # LN02 heights
    output_dir: Path = setting(Path("out"), exists=False)


@dataclass(frozen=True)
class ImagesSection:
    dir: Path = setting(Path("images"), kind="dir")
    pattern: str = "*.jpg"
    timestamp: str = setting("filename", choices=declared("frames", "TIMESTAMP_SOURCES"))
    filename_time_format: str = setting("m%y%m%d%H%M%S", kind="strptime")
    timezone: str = setting("Europe/Zurich", kind="timezone")
    every: dt.timedelta | None = None  # "7D", "12h", ... (parse_period)
    time_of_day: dt.time | None = None
    start: dt.datetime | None = None
    end: dt.datetime | None = setting(None, end_of_day=True)
    reference: str | None = None  # file stem of the reference frame; default: first usable
    mask: Path | None = None  # image mask (white = usable) in reference-frame pixels
    banner_rows: int | None = setting(None, min=0)  # rows of burnt-in text; None = detect


@dataclass(frozen=True)
class CameraSection:
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    azimuth_deg: float = 0.0
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    focal_length_mm: float | None = setting(None, gt=0)
    pixel_size_um: float | None = setting(None, gt=0)
    focal_px: float | None = setting(None, gt=0)
    principal_point: tuple[float, float] | None = None
    distortion: str = setting("auto", choices=tuple(CAMERA_DISTORTION))
    distortion_coefficients: tuple[float, ...] | None = setting(None, length=5)  # k1 k2 p1 p2 k3
    crs: str | None = setting(None, kind="crs")  # CRS of `position` when not the project CRS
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
    crs: str | None = setting(None, kind="crs")
    colour: str = setting("rgb", choices=declared("pointcloud", "COLOURS"))
    max_points: int = setting(30_000_000, gt=0)  # seeded random subsample above this many


@dataclass(frozen=True)
class RegistrationSection:
    """The keys of :class:`RegistrationOptions` that project.toml exposes (declared there),
    plus the back-projection threshold and the ground control points."""

    matcher: str = same_as(RegistrationOptions, "matcher")
    fallback_matcher: str = same_as(RegistrationOptions, "fallback_matcher")
    iterations: int = same_as(RegistrationOptions, "iterations")
    max_assign_px: float = same_as(RegistrationOptions, "max_assign_px")
    max_reprojection_px: float = setting(2.0, gt=0)  # back-projection (georeference), px
    min_inliers: int = same_as(RegistrationOptions, "min_inliers")
    max_heldout_px: float = same_as(RegistrationOptions, "max_heldout_px")
    warn_heldout_median_px: float = same_as(RegistrationOptions, "warn_heldout_median_px")
    warn_heldout_p95_px: float = same_as(RegistrationOptions, "warn_heldout_p95_px")
    choose_intrinsics: bool = same_as(RegistrationOptions, "choose_intrinsics")
    near_ground_scale: int = same_as(RegistrationOptions, "near_ground_scale")
    gcps: Path | None = None  # CSV id, x_px, y_px, E, N, H
    gcps_crs: str | None = setting(None, kind="crs")
    per_frame: bool = False

    def options(self, distortion: str = "auto") -> RegistrationOptions:
        """The options of ``register_camera``: this section's keys, the other options at
        their defaults; ``distortion``: the ``[camera] distortion`` key."""
        own = {f.name for f in dataclasses.fields(self)}
        return RegistrationOptions(
            distortion=CAMERA_DISTORTION[distortion],
            **{
                f.name: getattr(self, f.name)
                for f in dataclasses.fields(RegistrationOptions)
                if f.name in own
            },
        )


@dataclass(frozen=True)
class TrackingSection:
    method: str = setting("klt", choices=declared("tracking", "available_trackers"))
    grid_points: int = setting(2000, min=0)
    stable_points: int = setting(300, min=0)  # extra queries per stable polygon (0: none)
    batch_frames: int = setting(19, min=2)
    batch_overlap: int = setting(1, min=0)
    points: Path | None = None  # CSV id, x, y in reference-frame pixels
    patch: int = setting(5, min=1)  # odd
    checkpoint: Path | None = setting(None, exists=False)  # PIPs++ model-*.pth
    device: str = "auto"
    shift_correction: bool = True
    shift_model: str = setting("auto", choices=declared("stable_motion", "MODEL_CHOICES"))
    klt: KLTOptions = field(default_factory=KLTOptions)  # [tracking.klt]: the KLT cascade
    pips2: Pips2Options = field(default_factory=Pips2Options)  # [tracking.pips2]: PIPs++

    def tracker_options(self) -> dict:
        """The keyword options of ``make_tracker(method, ...)`` for this section."""
        network = {"checkpoint": self.checkpoint, "device": self.device}
        if self.method == "pips2":
            return {**network, **self.pips2.tracker_options()}
        if self.method == "klt":
            return dataclasses.asdict(self.klt)
        if self.method == "klt+pips2":
            return {
                **network,
                "klt": dataclasses.asdict(self.klt),
                "pips2": self.pips2.tracker_options(),
            }
        return {}


@dataclass(frozen=True)
class ZonesSection:
    path: Path | None = None
    field: str = "zone"
    layer: str | None = None


@dataclass(frozen=True)
class SurveySource:
    path: Path = setting(required="expected the path of a survey file")
    crs: str = setting(kind="crs", required='a CRS is required (e.g. "EPSG:2056")')
    columns: dict[str, str] = field(default_factory=dict)
    source: str | None = None  # default source label when the file has no source column
    time_format: str | None = None
    dayfirst: bool | None = None  # None: guessed from the dates
    timezone: str | None = setting(None, kind="timezone")  # of naive times; default images'


@dataclass(frozen=True)
class ReferenceSource:
    """A velocity-only reference series (``[[validation.reference]]``): a time or interval
    and a velocity per row, compared with the image velocities of ``zone`` or of the grid
    tracks within ``radius_m`` of ``position`` (E, N, project CRS); see reference_series."""

    path: Path = setting(required="expected the path of a reference series file")
    name: str | None = None  # series label; default the file's point_id column or stem
    zone: str | None = None
    position: tuple[float, float] | None = None
    radius_m: float = setting(20.0, gt=0)
    component: str = setting("3d", choices=declared("reference_series", "COMPONENTS"))
    units: str = setting("m/day", choices=declared("reference_series", "VELOCITY_UNITS"))
    columns: dict[str, str] = field(default_factory=dict)
    time_format: str | None = None
    dayfirst: bool | None = None
    timezone: str | None = setting(None, kind="timezone")  # of naive times; default images'


@dataclass(frozen=True)
class ValidationSection:
    path: Path | None = None
    crs: str | None = setting(None, kind="crs")
    columns: dict[str, str] = field(default_factory=dict)
    source: str | None = None
    time_format: str | None = None
    dayfirst: bool | None = None  # None: guessed from the dates
    timezone: str | None = setting(None, kind="timezone")
    tolerance_days: float = setting(3.5, gt=0)
    match: str = setting("nearest", choices=declared("validation", "MATCH_MODES"))
    extra: tuple[SurveySource, ...] = setting((), tables="with path and crs")
    reference: tuple[ReferenceSource, ...] = setting((), tables="with a path")

    def sources(self) -> list[SurveySource]:
        """All survey files: the main one (if any) and the extra ones."""
        out = []
        if self.path is not None:
            out.append(
                SurveySource(
                    self.path,
                    self.crs,
                    dict(self.columns),
                    self.source,
                    self.time_format,
                    self.dayfirst,
                    self.timezone,
                )
            )
        return out + list(self.extra)


@dataclass(frozen=True)
class KinematicsSection:
    """The keys of :class:`VelocityOptions` that project.toml exposes (declared there)."""

    lod_rule: str = same_as(VelocityOptions, "lod_rule")
    lod_k: float = same_as(VelocityOptions, "lod_k")
    outlier_rule: str | None = same_as(VelocityOptions, "outlier_rule")
    lod_ground: str = same_as(VelocityOptions, "lod_ground")
    coherence_sigma: float = same_as(VelocityOptions, "coherence_sigma")
    interval_frames: int = same_as(VelocityOptions, "interval_frames")

    def options(self) -> VelocityOptions:
        """The options of ``compute_velocities``: this section's keys, the others at their
        defaults."""
        return VelocityOptions(**{f.name: getattr(self, f.name) for f in dataclasses.fields(self)})


@dataclass(frozen=True)
class ExportSection:
    raster_resolution_m: float = setting(2.0, gt=0)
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
    workers: int = setting(1, min=1)
    threads: int = setting(0, min=0)  # batches at once in this process (workers = 1); 0: cores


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


def _value_type(hint):
    """``X | None`` -> X; other hints unchanged."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


class _Reader:
    """Typed access to one TOML table, recording which keys were used."""

    def __init__(self, file: Path, section: str, table: dict, root: Path):
        self.file, self.section, self.table, self.root = file, section, table, root
        self.used: set[str] = set()

    def err(self, key: str, msg: str) -> ConfigError:
        return ConfigError(msg, path=self.file, key=f"{self.section}.{key}")

    def has(self, key):
        return key in self.table

    def fields(self, cls, *, check_files: bool = True) -> dict:
        """name -> value of every field of the dataclass ``cls``: read from the table and
        validated against the field's declaration, or its default when the key is absent."""
        hints = typing.get_type_hints(cls)
        return {
            f.name: self.field(f, _value_type(hints[f.name]), check_files)
            for f in dataclasses.fields(cls)
        }

    def field(self, f: dataclasses.Field, t, check_files: bool):
        """The value of field ``f`` (value type ``t``): type by the annotation, then the
        declared choices, limits and reader hints (``kind``, ``exists``, ...)."""
        key, meta = f.name, f.metadata
        self.used.add(key)
        exists = check_files and meta.get("exists", True)
        if key not in self.table:
            if "required" in meta:
                raise self.err(key, meta["required"])
            v = default_of(f)
            return self.path(key, v, exists, meta.get("kind")) if isinstance(v, Path) else v
        v = self.table[key]
        if t is bool:
            return self.bool(key, v)
        if t in (int, float):
            n = self.number(key, v, integer=t is int)
            problem = limit_problem(f, v)  # the value as written, in the message
            if problem:
                raise self.err(key, problem)
            return n
        if t is Path:
            return self.path(key, v, exists, meta.get("kind"))
        if t is dt.timedelta:
            return self.period(key, v)
        if t is dt.time:
            return self.time_of_day(key, v)
        if t is dt.datetime:
            return self.datetime(key, v, end=meta.get("end_of_day", False))
        if typing.get_origin(t) is dict:
            return self.mapping(key, v)
        if dataclasses.is_dataclass(t):
            return self.options(key, v, t)
        if typing.get_origin(t) is tuple:
            args = typing.get_args(t)
            if dataclasses.is_dataclass(args[0]):
                return self.tables(key, v, args[0], meta.get("tables", ""), check_files)
            return self.vector(key, v, meta.get("length", len(args)))
        s = self.str(key, v)
        problem = choice_problem(f, s) or self.text_problem(key, s, meta.get("kind"))
        if problem:
            raise self.err(key, problem)
        return s

    def str(self, key, v):
        if not isinstance(v, str):
            raise self.err(key, f"expected a string, got {type(v).__name__} {v!r}")
        return v

    def text_problem(self, key, v, kind) -> str | None:
        """What is wrong with the string ``v`` of a ``kind`` (crs, timezone, strptime)."""
        if kind == "crs":
            from .crs import get_crs  # numpy and pyproj: loading a config stays light

            get_crs(v, path=self.file, key=f"{self.section}.{key}")
        elif kind == "timezone":
            try:
                zoneinfo.ZoneInfo(v)
            except Exception:
                return (
                    f'unknown time zone {v!r}; expected an IANA name like "Europe/Zurich" or "UTC"'
                )
        elif kind == "strptime" and "%" not in v:
            return f"expected a strptime format with % codes, got {v!r}"
        return None

    def number(self, key, v, *, integer=False):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.err(key, f"expected a number, got {type(v).__name__} {v!r}")
        if integer and not float(v).is_integer():
            raise self.err(key, f"expected an integer, got {v!r}")
        return int(v) if integer else float(v)

    def bool(self, key, v):
        if not isinstance(v, bool):
            raise self.err(key, f"expected true or false, got {v!r}")
        return v

    def vector(self, key, v, n):
        if (
            not isinstance(v, (list, tuple))
            or len(v) != n
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
        ):
            raise self.err(key, f"expected a list of {n} numbers, got {v!r}")
        return tuple(float(x) for x in v)

    def path(self, key, v, must_exist=True, kind=None):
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
                raise MissingFileError(
                    f"{what} not found: {p}", path=self.file, key=f"{self.section}.{key}"
                )
        return p

    def options(self, key, v, cls):
        """A domain options object (e.g. :class:`KLTOptions`) from the table ``key``: its
        keys read like a section's (types by the annotations, unknown keys refused), then
        the object's own checks."""
        if not isinstance(v, dict):
            raise self.err(key, f"expected a table of {cls.__name__} options, got {v!r}")
        sub = _Reader(self.file, f"{self.section}.{key}", v, self.root)
        values = sub.fields(cls, check_files=False)
        sub.finish()
        try:
            return cls(**values)
        except ConfigError:
            raise
        except InputError as exc:
            name = (exc.key or "").rpartition(".")[2]
            raise sub.err(name, exc.message) if name in v else self.err(key, exc.message) from None

    def mapping(self, key, v):
        if not isinstance(v, dict) or not all(isinstance(x, str) for x in v.values()):
            raise self.err(key, f"expected a table of column names (strings), got {v!r}")
        return dict(v)

    def period(self, key, v):
        text = self.str(key, v)
        try:
            return parse_period(text) if text else None
        except ValueError as exc:
            raise self.err(key, str(exc)) from None

    def time_of_day(self, key, v):
        if isinstance(v, dt.time):
            return v
        if isinstance(v, str):
            try:
                return dt.time.fromisoformat(v.strip())
            except ValueError:
                pass
        raise self.err(key, f'expected a time of day like "12:00", got {v!r}')

    def datetime(self, key, v, *, end=False):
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
        raise self.err(key, f"expected a date like 2022-06-06 or a date-time, got {v!r}")

    def tables(self, key, v, cls, what, check_files):
        """``[[section.key]]`` tables -> a tuple of ``cls``, each validated like a section."""
        if not isinstance(v, list) or not all(isinstance(t, dict) for t in v):
            raise self.err(key, f"expected [[{self.section}.{key}]] tables {what}")
        out = []
        for i, table in enumerate(v):
            r = _Reader(self.file, f"{self.section}.{key}[{i}]", table, self.root)
            check = _TABLE_CHECKS.get(cls, _no_check)
            out.append(check(r, cls(**r.fields(cls, check_files=check_files)), {}))
            r.finish()
        return tuple(out)

    def finish(self):
        unknown = set(self.table) - self.used
        for key in sorted(unknown):
            close = difflib.get_close_matches(key, sorted(self.used), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise self.err(key, f"unknown key{hint}; see docs/configuration.md for the keys")


_PERIOD = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([smhDW])\s*$")
_PERIOD_UNITS = {"s": "seconds", "m": "minutes", "h": "hours", "D": "days", "W": "weeks"}


def parse_period(text: str) -> dt.timedelta:
    """ "7D" -> 7 days; units s, m (minutes), h, D, W."""
    m = _PERIOD.match(text or "")
    if not m:
        raise ValueError(f"expected a period like '7D', '12h', '1W', got {text!r}")
    return dt.timedelta(**{_PERIOD_UNITS[m.group(2)]: float(m.group(1))})


# ------------------------------------------------- checks across the keys of one section
# check(reader, section, data) -> the section (possibly completed); raises ConfigError.


def _check_project(r, s, data):
    if not r.has("name"):
        s = dataclasses.replace(s, name=r.file.parent.name or s.name)
    return s


def _check_images(r, s, data):
    if s.start and s.end and s.end < s.start:
        raise r.err("end", "end is before start")
    return s


def _check_camera(r, s, data):
    pc = data.get("pointcloud", {})
    # registration needs a starting camera
    pose_needed = bool(pc.get("path") or pc.get("dem")) and s.file is None
    if pose_needed and not r.has("position"):
        raise r.err(
            "position",
            "the approximate camera position [E, N, H] is required "
            '(or a known camera: file = "camera.json")',
        )
    if (
        pose_needed
        and s.focal_px is None
        and (s.focal_length_mm is None or s.pixel_size_um is None)
    ):
        raise r.err("focal_length_mm", "give focal_px, or focal_length_mm and pixel_size_um")
    return s


def _check_pointcloud(r, s, data):
    if "pointcloud" in data and s.path is None and s.dem is None:
        raise r.err(
            "path",
            "give a LAS/LAZ point cloud (path) or a DEM (dem) + orthophoto; "
            "leave out [pointcloud] for results in image coordinates only",
        )
    if s.dem is not None and s.orthophoto is None:
        raise r.err("orthophoto", "a DEM needs an orthophoto GeoTIFF for the colours")
    return s


def _check_registration(r, s, data):
    if s.per_frame:
        raise r.err(
            "per_frame",
            "per-frame registration is not available in this version; "
            "use the homography stabilisation (per_frame = false)",
        )
    return s


def _check_tracking(r, s, data):
    if s.patch % 2 == 0:
        raise r.err("patch", f"expected an odd patch size (e.g. 5), got {s.patch}")
    if s.batch_overlap >= s.batch_frames:
        raise r.err("batch_overlap", "must be smaller than tracking.batch_frames")
    if s.method in ("pips2", "klt+pips2") and s.checkpoint is None:
        raise r.err("checkpoint", f'method "{s.method}" needs the PIPs++ checkpoint (model-*.pth)')
    return s


def _check_validation(r, s, data):
    if s.path is not None and s.crs is None:
        raise r.err("crs", 'the survey file\'s CRS is required (e.g. "EPSG:21781" for LV03)')
    return s


def _check_compute(r, s, data):
    if s.scheduler and "://" not in s.scheduler:
        raise r.err(
            "scheduler", 'expected a dask.distributed scheduler address such as "tcp://host:8786"'
        )
    return s


def _check_reference(r, s, data):
    if s.zone is not None and s.position is not None:
        raise r.err("position", "give zone or position, not both")
    return s


def _no_check(r, s, data):
    return s


_TABLE_CHECKS = {ReferenceSource: _check_reference}


#: section name -> (dataclass, check across its keys), in the order of :class:`Project`
_SECTIONS = {
    "project": (ProjectSection, _check_project),
    "images": (ImagesSection, _check_images),
    "camera": (CameraSection, _check_camera),
    "pointcloud": (PointcloudSection, _check_pointcloud),
    "registration": (RegistrationSection, _check_registration),
    "tracking": (TrackingSection, _check_tracking),
    "zones": (ZonesSection, _no_check),
    "validation": (ValidationSection, _check_validation),
    "kinematics": (KinematicsSection, _no_check),
    "export": (ExportSection, _no_check),
    "compute": (ComputeSection, _check_compute),
}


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
            close = difflib.get_close_matches(key, list(_SECTIONS), n=1)
            hint = f" (did you mean [{close[0]}]?)" if close else ""
            raise ConfigError(f"unknown section [{key}]{hint}", path=file, key=key)
        if not isinstance(data[key], dict):
            raise ConfigError("expected a table (section)", path=file, key=key)
    sections = {}
    for name, (cls, check) in _SECTIONS.items():
        r = _Reader(file, name, data.get(name, {}), root)
        sections[name] = check(r, cls(**r.fields(cls, check_files=check_files)), data)
        r.finish()
    return Project(file, root, **sections)


def replace(project: Project, section: str, **changes: Any) -> Project:
    """A copy of ``project`` with some keys of one section changed (for tools and tests)."""
    new_section = dataclasses.replace(getattr(project, section), **changes)
    return dataclasses.replace(project, **{section: new_section})
