"""The config schema: one declaration per key (default, choices, limits) in the section
dataclasses, choice lists taken from the domain modules, generic validation by the reader."""

from __future__ import annotations

import dataclasses
import textwrap
from pathlib import Path

import pytest

from timelapse_velocity import (
    config,
    frames,
    kinematics,
    matching,
    pointcloud,
    reference_series,
    validation,
)
from timelapse_velocity.config import load_project
from timelapse_velocity.errors import ConfigError, InputError
from timelapse_velocity.registration_options import (
    CAMERA_DISTORTION,
    DISTORTION_MODES,
    RegistrationOptions,
)
from timelapse_velocity.schema import choices_of, default_of
from timelapse_velocity.tracking import available_trackers, base

#: sections that may be given empty ([pointcloud] present needs a path or a DEM)
EMPTY_OK = [
    f.name
    for f in dataclasses.fields(config.Project)
    if f.name not in ("path", "root", "pointcloud")
]


def write(d: Path, text: str) -> Path:
    p = d / "project.toml"
    p.write_text(textwrap.dedent(text))
    return p


def _field(cls, name):
    return next(f for f in dataclasses.fields(cls) if f.name == name)


@pytest.mark.parametrize("with_tables", [False, True])
def test_defaults_are_what_the_reader_gives_for_empty_sections(tmp_path, with_tables):
    text = "".join(f"[{name}]\n" for name in EMPTY_OK) if with_tables else ""
    p = load_project(write(tmp_path, text), check_files=False)
    for f in dataclasses.fields(config.Project):
        if f.name in ("path", "root"):
            continue
        section = getattr(p, f.name)
        for sf in dataclasses.fields(section):
            expected = default_of(sf)
            if isinstance(expected, Path):  # resolved against the project folder
                expected = tmp_path / expected
            if (f.name, sf.name) == ("project", "name"):  # default: the folder's name
                expected = tmp_path.name
            assert getattr(section, sf.name) == expected, f"{f.name}.{sf.name}"


@pytest.mark.parametrize(
    "cls,key,declared",
    [
        (config.RegistrationSection, "matcher", lambda: matching.METHODS),
        (config.TrackingSection, "method", available_trackers),
        (config.KinematicsSection, "lod_rule", lambda: kinematics.LOD_RULES),
        (
            config.KinematicsSection,
            "outlier_rule",
            lambda: [r for r in kinematics.OUTLIER_RULES if r is not None],
        ),
        (config.KinematicsSection, "lod_ground", lambda: kinematics.LOD_GROUNDS),
        (config.CameraSection, "distortion", lambda: CAMERA_DISTORTION),
        (config.PointcloudSection, "colour", lambda: pointcloud.COLOURS),
        (config.ImagesSection, "timestamp", lambda: frames.TIMESTAMP_SOURCES),
        (config.ValidationSection, "match", lambda: validation.MATCH_MODES),
        (config.ReferenceSource, "component", lambda: reference_series.COMPONENTS),
        (config.ReferenceSource, "units", lambda: reference_series.VELOCITY_UNITS),
        (RegistrationOptions, "distortion", lambda: DISTORTION_MODES),
    ],
)
def test_choices_come_from_the_domain_declarations(cls, key, declared):
    assert choices_of(_field(cls, key)) == tuple(declared())


def test_registration_keys_are_the_options_declarations():
    for f in dataclasses.fields(config.RegistrationSection):
        if f.name in {o.name for o in dataclasses.fields(RegistrationOptions)}:
            o = _field(RegistrationOptions, f.name)
            assert (f.default, dict(f.metadata)) == (o.default, dict(o.metadata)), f.name
    assert set(CAMERA_DISTORTION.values()) <= set(DISTORTION_MODES)


def test_registration_section_builds_the_options():
    reg = config.RegistrationSection(matcher="sift", min_inliers=12, max_heldout_px=1.5)
    opts = reg.options("k1k2p1p2k3")
    assert opts == RegistrationOptions(
        matcher="sift", min_inliers=12, max_heldout_px=1.5, distortion="full"
    )
    assert config.RegistrationSection().options() == RegistrationOptions()


def test_a_registered_tracker_is_a_valid_method(tmp_path, monkeypatch):
    path = write(tmp_path, '[tracking]\nmethod = "mytracker"\n')
    expected = (
        r"\[tracking\.method\]: expected one of 'klt', 'klt\+pips2', 'pips2', got 'mytracker'"
    )
    with pytest.raises(ConfigError, match=expected):
        load_project(path, check_files=False)
    monkeypatch.setitem(base._REGISTRY, "mytracker", lambda **kw: None)
    assert load_project(path, check_files=False).tracking.method == "mytracker"


def test_a_declared_matcher_is_a_valid_matcher(tmp_path, monkeypatch):
    monkeypatch.setattr(matching, "METHODS", matching.METHODS + ("orb",))
    path = write(tmp_path, '[registration]\nmatcher = "orb"\n')
    assert load_project(path, check_files=False).registration.matcher == "orb"
    assert RegistrationOptions(matcher="orb").matcher == "orb"


@pytest.mark.parametrize(
    "key,value,words",
    [
        ("kinematics.lod_rule", '"p99"', "expected one of 'p95', 'mean2sd', 'mad', 'mean'"),
        ("kinematics.outlier_rule", '"iqr5"', "expected one of 'iqr25', 'iqr10', got 'iqr5'"),
        ("kinematics.lod_ground", '"all"', "expected one of 'stable', 'outside_moving'"),
        ("kinematics.coherence_sigma", "-1.0", "expected a number >= 0, got -1.0"),
        ("camera.distortion", '"k1"', "expected one of 'none', 'auto', 'k1k2p1p2k3', got 'k1'"),
        ("images.timestamp", '"mtime"', "expected one of 'filename', 'exif'"),
        ("validation.match", '"linear"', "expected one of 'nearest', 'interpolate'"),
        ("registration.matcher", '"orb"', "expected one of 'sift', 'lightglue', 'xfeat'"),
        ("registration.min_inliers", "3", "expected a number >= 6, got 3"),
        ("registration.iterations", "0", "expected a number >= 1, got 0"),
        ("registration.max_assign_px", "0", "expected a positive number, got 0"),
        ("registration.max_heldout_px", "-1.0", "expected a positive number, got -1.0"),
        ("tracking.grid_points", "-5", "expected a number >= 0, got -5"),
        ("tracking.batch_frames", "2.5", "expected an integer, got 2.5"),
        ("images.banner_rows", "-1", "expected a number >= 0, got -1"),
        ("validation.tolerance_days", "0", "expected a positive number"),
        ("export.raster_resolution_m", '"2 m"', "expected a number, got str '2 m'"),
        ("export.laz", '"yes"', "expected true or false"),
        ("compute.workers", "0", "expected a number >= 1, got 0"),
        ("compute.threads", "-1", "expected a number >= 0, got -1"),
    ],
)
def test_invalid_values_name_file_key_and_allowed_values(tmp_path, key, value, words):
    section, name = key.split(".")
    path = write(tmp_path, f"[{section}]\n{name} = {value}\n")
    with pytest.raises(ConfigError) as ei:
        load_project(path, check_files=False)
    msg = str(ei.value)
    assert str(path) in msg and f"[{key}]" in msg and words in msg, msg


def test_reference_table_keys_are_validated_too(tmp_path):
    (tmp_path / "theo.csv").write_text("DATE;velocity_md\n")
    path = write(tmp_path, '[[validation.reference]]\npath = "theo.csv"\nunits = "km/h"\n')
    units = r"'m/day', 'cm/day', 'mm/day', 'm/year'"
    with pytest.raises(
        ConfigError, match=r"\[validation\.reference\[0\]\.units\]: expected one of " + units
    ):
        load_project(path, check_files=False)


@pytest.mark.parametrize(
    "changes,key,words",
    [
        ({"min_inliers": 2}, "registration.min_inliers", ">= 6"),
        ({"matcher": "orb"}, "registration.matcher", "'sift', 'lightglue', 'xfeat'"),
        ({"distortion": "k1k2p1p2k3"}, "registration.distortion", "'none', 'auto', 'k1k2', 'full'"),
        ({"ransac_px": 0.0}, "registration.ransac_px", "positive"),
    ],
)
def test_registration_options_check_their_declarations(changes, key, words):
    with pytest.raises(InputError) as ei:
        RegistrationOptions(**changes)
    assert ei.value.key == key and words in str(ei.value)
    with pytest.raises(InputError):
        RegistrationOptions().replace(**changes)


DEM_ONLY = '[camera]\nposition = [0, 0, 0]\nfocal_px = 900\n[pointcloud]\ndem = "d.tif"\n'
OVERLAP_AS_LONG_AS_BATCH = "[tracking]\nbatch_frames = 5\nbatch_overlap = 5\n"
REFERENCE_WITHOUT_PATH = '[[validation.reference]]\nzone = "moving"\n'


@pytest.mark.parametrize(
    "text,key,words",
    [
        ("[images]\nstart = 2022-07-01\nend = 2022-06-01\n", "images.end", "end is before start"),
        (DEM_ONLY, "pointcloud.orthophoto", "needs an orthophoto"),
        ('[pointcloud]\ncrs = "EPSG:2056"\n', "pointcloud.path", "give a LAS/LAZ point cloud"),
        ("[registration]\nper_frame = true\n", "registration.per_frame", "not available"),
        (OVERLAP_AS_LONG_AS_BATCH, "tracking.batch_overlap", "smaller than tracking.batch_frames"),
        ('[compute]\nscheduler = "host:8786"\n', "compute.scheduler", "tcp://host:8786"),
        ('[[validation.extra]]\ncrs = "EPSG:2056"\n', "validation.extra[0].path", "a survey file"),
        ('[[validation.extra]]\npath = "s.csv"\n', "validation.extra[0].crs", "a CRS is required"),
        ('[validation]\nextra = "s.csv"\n', "validation.extra", "[[validation.extra]] tables"),
        (REFERENCE_WITHOUT_PATH, "validation.reference[0].path", "a reference series file"),
    ],
)
def test_checks_across_keys_name_file_and_key(tmp_path, text, key, words):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as ei:
        load_project(path, check_files=False)
    msg = str(ei.value)
    assert str(path) in msg and f"[{key}]" in msg and words in msg, msg
