"""project.toml parsing: every contract key, path resolution, and errors that name file + key."""

from __future__ import annotations

import datetime as dt
import re
import textwrap

import pytest

from timelapse_velocity.config import load_project, parse_period
from timelapse_velocity.errors import ConfigError, CRSError, InputError, MissingFileError
from timelapse_velocity.tracking.klt_options import KLTOptions

FULL = """
[project]
name = "grabengufer-wcam05"
output_dir = "out"
crs = "EPSG:2056"

[images]
dir = "images"
timezone = "Europe/Zurich"
pattern = "*.jpg"
timestamp = "filename"
filename_time_format = "m%y%m%d%H%M%S"
every = "7D"
time_of_day = "12:00"
start = 2022-06-06
end = 2022-10-17

[camera]
position = [2629114.0, 1105319.0, 2870.0]
azimuth_deg = 235.0
pitch_deg = -10.0
roll_deg = 0.0
focal_length_mm = 5.4
pixel_size_um = 3.125
distortion = "auto"

[pointcloud]
path = "uav_2023.laz"
crs = "EPSG:2056"
colour = "rgb"

[registration]
matcher = "lightglue"
iterations = 3
max_assign_px = 2.5
max_reprojection_px = 2.0

[tracking]
method = "klt"
grid_points = 2000
batch_frames = 19
points = "points.csv"
patch = 5

[zones]
path = "zones.gpkg"

[validation]
path = "survey.csv"
crs = "EPSG:21781"

[export]
raster_resolution_m = 2.0
monthly_rasters = true
"""


@pytest.fixture
def project_dir(tmp_path):
    (tmp_path / "images").mkdir()
    for name in ("uav_2023.laz", "points.csv", "zones.gpkg", "survey.csv"):
        (tmp_path / name).write_bytes(b"x")
    return tmp_path


def write(d, text):
    p = d / "project.toml"
    p.write_text(textwrap.dedent(text))
    return p


def test_every_contract_key_is_accepted(project_dir):
    p = load_project(write(project_dir, FULL))
    assert p.project.name == "grabengufer-wcam05"
    assert p.output_dir == project_dir / "out"
    assert p.images.dir == project_dir / "images"
    assert p.images.every == dt.timedelta(days=7)
    assert p.images.time_of_day == dt.time(12, 0)
    assert p.images.start == dt.datetime(2022, 6, 6)
    assert p.images.end.date() == dt.date(2022, 10, 17) and p.images.end.hour == 23
    assert p.camera.position == (2629114.0, 1105319.0, 2870.0)
    assert p.camera.focal_pixels() == pytest.approx(5.4 * 1000 / 3.125)
    assert p.pointcloud.path == project_dir / "uav_2023.laz"
    assert p.registration.max_assign_px == 2.5
    assert p.tracking.batch_frames == 19 and p.tracking.patch == 5
    assert p.tracking.points == project_dir / "points.csv"
    assert p.validation.crs == "EPSG:21781"
    assert [s.path.name for s in p.validation.sources()] == ["survey.csv"]
    assert p.export.raster_resolution_m == 2.0 and p.export.monthly_rasters


@pytest.mark.parametrize(
    "old,new,key,words",
    [
        ('dir = "images"', 'dir = "nowhere"', "images.dir", "folder not found"),
        ('crs = "EPSG:21781"', 'crs = "EPSG:99999999"', "validation.crs", "unknown CRS"),
        ("batch_frames = 19", "batch_frames = 1", "tracking.batch_frames", ">= 2"),
        ("batch_frames = 19", 'batch_frames = "19"', "tracking.batch_frames", "expected a number"),
        ('matcher = "lightglue"', 'matcher = "superpoint"', "registration.matcher", "one of"),
        ('every = "7D"', 'every = "weekly"', "images.every", "period"),
        ('timezone = "Europe/Zurich"', 'timezone = "Mars/Olympus"', "images.timezone", "time zone"),
        ("patch = 5", "patch = 4", "tracking.patch", "odd"),
        (
            "grid_points = 2000",
            "grid_point = 2000",
            "tracking.grid_point",
            "did you mean 'grid_points'",
        ),
        ('time_of_day = "12:00"', 'time_of_day = "noon"', "images.time_of_day", "time of day"),
        (
            "position = [2629114.0, 1105319.0, 2870.0]",
            "position = [1, 2]",
            "camera.position",
            "3 numbers",
        ),
    ],
)
def test_errors_name_file_and_key(project_dir, old, new, key, words):
    assert old in FULL
    path = write(project_dir, FULL.replace(old, new))
    with pytest.raises(InputError) as ei:
        load_project(path)
    msg = str(ei.value)
    assert str(path) in msg and f"[{key}]" in msg and words in msg


def test_missing_file_is_filenotfound(project_dir):
    path = write(project_dir, FULL.replace('path = "zones.gpkg"', 'path = "nope.gpkg"'))
    with pytest.raises(MissingFileError) as ei:
        load_project(path)
    assert isinstance(ei.value, FileNotFoundError) and "[zones.path]" in str(ei.value)


def test_unknown_crs_is_crserror(project_dir):
    path = write(project_dir, FULL.replace('out"\ncrs = "EPSG:2056"', 'out"\ncrs = "LV95-ish"'))
    with pytest.raises(CRSError, match=r"\[project.crs\].*unknown CRS"):
        load_project(path)


def test_unknown_section_and_bad_toml(project_dir):
    with pytest.raises(ConfigError, match=r"did you mean \[tracking\]"):
        load_project(write(project_dir, FULL + "\n[trackin]\nx = 1\n"))
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_project(write(project_dir, "[project\nname="))


def test_survey_needs_crs_and_pips_needs_checkpoint(project_dir):
    with pytest.raises(ConfigError, match=r"\[validation.crs\]"):
        load_project(write(project_dir, FULL.replace('crs = "EPSG:21781"', "")))
    for method in ("pips2", "klt+pips2"):
        with pytest.raises(ConfigError, match=rf'\[tracking.checkpoint\].*"{re.escape(method)}"'):
            load_project(write(project_dir, FULL.replace('method = "klt"', f'method = "{method}"')))


def test_klt_plus_pips2_options_carry_the_klt_table(project_dir):
    ckpt = project_dir / "model-000200000.pth"
    ckpt.write_bytes(b"")
    text = FULL.replace('method = "klt"', f'method = "klt+pips2"\ncheckpoint = "{ckpt}"')
    cfg = load_project(write(project_dir, text + "\n[tracking.klt]\nwin = 25\n"))
    opts = cfg.tracking.tracker_options()
    assert opts["checkpoint"] == ckpt and opts["device"] == "auto"
    assert opts["klt"]["win"] == 25 and opts["klt"]["ncc_min"] == KLTOptions().ncc_min


def test_toml_cannot_execute_code(project_dir):
    # a project file is data: strings that look like code stay strings
    text = FULL.replace(
        'name = "grabengufer-wcam05"', "name = \"__import__('os').system('false')\""
    )
    p = load_project(write(project_dir, text))
    assert p.project.name.startswith("__import__")


@pytest.mark.parametrize("text,days", [("7D", 7), ("1W", 7), ("12h", 0.5), ("90m", 90 / 1440)])
def test_parse_period(text, days):
    assert parse_period(text).total_seconds() == pytest.approx(days * 86400)


def test_tracking_klt_table_builds_the_trackers_options(project_dir):
    from timelapse_velocity.tracking import make_tracker

    klt = "\n[tracking.klt]\nrecover_ncc = 0.35\nwin = 25\nmax_gap = 6\n"
    p = load_project(write(project_dir, FULL + klt))
    assert (p.tracking.klt.recover_ncc, p.tracking.klt.win, p.tracking.klt.max_gap) == (0.35, 25, 6)
    tracker = make_tracker(p.tracking.method, **p.tracking.tracker_options())
    assert tracker.options == p.tracking.klt
    # without the table: the tracker's defaults
    assert load_project(write(project_dir, FULL)).tracking.tracker_options()["recover_ncc"] == 0.5


@pytest.mark.parametrize(
    "line, match",
    [
        (
            "recover_nc = 0.3",
            r"\[tracking.klt.recover_nc\]: unknown key \(did you mean 'recover_ncc'",
        ),
        ("win = 2", r"\[tracking.klt.win\]: KLT option win: expected an integer >= 3, got 2"),
        ('win = "a"', r"\[tracking.klt.win\]: expected a number"),
        ('normalize = "x"', r"\[tracking.klt.normalize\]: unknown KLT normalize mode"),
        ("prefetch = 3", r"\[tracking.klt.prefetch\]: expected true or false"),
    ],
)
def test_tracking_klt_table_errors_name_the_key(project_dir, line, match):
    with pytest.raises(ConfigError, match=match):
        load_project(write(project_dir, FULL + f"\n[tracking.klt]\n{line}\n"))
