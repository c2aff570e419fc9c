"""Property tests (issue 8, hypothesis): camera round trips beyond tests/test_camera.py, CRS
round trips over Switzerland, file-name timestamps, and config parsing of arbitrary TOML.

Example counts: run with ``--hypothesis-show-statistics``.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import math
import tomllib
import zoneinfo
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from strategies import angles, lens  # tests/ is on sys.path

from timelapse_velocity.camera import Camera
from timelapse_velocity.errors import ConfigError, InputError

# ----------------------------------------------------------------------------- camera

swiss_en = st.tuples(st.floats(2_490_000, 2_830_000), st.floats(1_080_000, 1_290_000))


def _camera(a, f, dist, centre=(2628620.0, 1104520.0, 2800.0), cx=None, cy=None):
    return Camera.from_pose(1024, 768, list(centre), *a, focal_px=f, cx=cx, cy=cy, dist=dist)


@settings(max_examples=200, deadline=None)
@given(
    angles,
    st.floats(800, 4000),
    st.floats(-0.1, 0.1),
    st.floats(0, 0.02),
    st.floats(412, 612),
    st.floats(284, 484),
    st.integers(0, 2**31 - 1),
)
def test_world_points_project_then_rays_pass_through_them(a, f, k1, k2, cx, cy, seed):
    """World first (test_camera goes pixel first): points in the view -> pixels -> rays;
    each ray passes within 1 mm of its point at 50..5000 m, with an off-centre principal
    point. Lenses whose distortion is invertible over the image (normalised radius < 1; at
    f = 500 px and k1 = -0.06 the image corners lie outside the distortion's range and rays()
    returns meaningless directions there, not NaN)."""
    cam = _camera(a, f, [k1, k2, 0.0, 0.0, 0.0], cx=cx, cy=cy)
    rng = np.random.default_rng(seed)
    px0 = rng.uniform([0, 0], [1023, 767], (40, 2))
    xyz = cam.C + cam.rays(px0) * rng.uniform(50, 5000, (40, 1))
    px, depth = cam.project(xyz)
    assert np.all(depth > 0)
    rays = cam.rays(px)
    v = xyz - cam.C
    along = np.sum(v * rays, axis=1)
    off = np.linalg.norm(v - along[:, None] * rays, axis=1)
    assert np.all(along > 0) and off.max() < 1e-3
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)


@settings(max_examples=150, deadline=None)
@given(
    angles,
    st.floats(500, 4000),
    swiss_en,
    st.floats(300, 4500),
    st.tuples(st.floats(-5000, 5000), st.floats(-5000, 5000), st.floats(-500, 500)),
)
def test_projection_is_invariant_to_a_common_translation(a, f, en, h, shift):
    """Moving camera and points together leaves pixels unchanged (to 1e-6 px) anywhere in
    LV95: no precision loss from 7-digit coordinates."""
    cam = _camera(a, f, None, centre=(en[0], en[1], h))
    moved = _camera(a, f, None, centre=(en[0] + shift[0], en[1] + shift[1], h + shift[2]))
    rng = np.random.default_rng(1)
    xyz = cam.C + cam.rays(rng.uniform([0, 0], [1023, 767], (20, 2))) * 300.0
    p0, _ = cam.project(xyz)
    p1, _ = moved.project(xyz + np.asarray(shift))
    assert np.abs(p0 - p1).max() < 1e-6


@settings(max_examples=150, deadline=None)
@given(angles, st.floats(500, 4000), lens())
def test_camera_dict_round_trip_keeps_the_projection(a, f, dist):
    cam = _camera(a, f, dist)
    back = Camera.from_dict(cam.to_dict())
    rng = np.random.default_rng(2)
    xyz = cam.C + cam.rays(rng.uniform([0, 0], [1023, 767], (20, 2))) * 500.0
    assert np.abs(cam.project(xyz)[0] - back.project(xyz)[0]).max() < 1e-9
    assert np.allclose(back.angles, cam.angles, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-0.1, 0.1),
    st.floats(0, 0.02),
    st.floats(-1e-3, 1e-3),
    st.floats(-1e-3, 1e-3),
    st.floats(-0.5, 0.5),
    st.floats(-0.4, 0.4),
)
def test_undistort_inverts_distort(k1, k2, p1, p2, xn, yn):
    cam = _camera((0, 0, 0), 1000.0, [k1, k2, p1, p2, 0.0])
    xd, yd = cam.distort_normalized(np.array([xn]), np.array([yn]))
    px = np.column_stack([cam.K[0, 0] * xd + cam.K[0, 2], cam.K[1, 1] * yd + cam.K[1, 2]])
    und = cam.undistort_normalized(px)
    assert np.abs(und - [[xn, yn]]).max() < 1e-7  # ~1e-4 px at f = 1000 px


# ----------------------------------------------------------------------------- CRS


@settings(max_examples=200, deadline=None)
@given(swiss_en, st.floats(200, 4600))
def test_lv95_lv03_round_trip_within_a_millimetre(en, h):
    from timelapse_velocity.crs import transform_xyz

    p = np.array([[en[0], en[1], h]])
    lv03 = transform_xyz(p, "EPSG:2056", "EPSG:21781")
    back = transform_xyz(lv03, "EPSG:21781", "EPSG:2056")
    assert np.abs(back - p).max() < 1e-3
    # LV03 = LV95 - (2 000 000, 1 000 000) up to the FINELTRA distortions (< 2 m)
    d = lv03[0, :2] - (p[0, :2] - [2_000_000, 1_000_000])
    assert np.abs(d).max() < 2.0
    assert lv03[0, 2] == pytest.approx(h, abs=1e-6)  # heights pass through


@settings(max_examples=200, deadline=None)
@given(swiss_en)
def test_lv95_wgs84_round_trip_within_a_millimetre(en):
    from timelapse_velocity.crs import transform_xyz

    p = np.array([en])
    ll = transform_xyz(p, "EPSG:2056", "EPSG:4326")  # always_xy: lon, lat
    assert 5.5 < ll[0, 0] < 10.8 and 45.6 < ll[0, 1] < 48.0
    back = transform_xyz(ll, "EPSG:4326", "EPSG:2056")
    # 1.1-1.2 mm systematic: the 3-parameter datum shift (CH1903+ to WGS 84 (1)) is applied at
    # ellipsoidal height 0 on each side (heights are not carried through 2D lon/lat), so the
    # round trip is not exact; measured max 1.20 mm over 2000 points in Switzerland
    assert np.abs(back - p).max() < 1.5e-3


def test_lv95_wgs84_reference_point():
    """Bern, old observatory: LV95 (2 600 000, 1 200 000) = 46.95108 N, 7.43864 E
    (swisstopo's projection origin), within 1e-5 degrees (~1 m)."""
    from timelapse_velocity.crs import transform_xyz

    lon, lat = transform_xyz(np.array([[2_600_000.0, 1_200_000.0]]), "EPSG:2056", "EPSG:4326")[0]
    assert lat == pytest.approx(46.95108, abs=1e-5) and lon == pytest.approx(7.43864, abs=1e-5)


# ----------------------------------------------------------------------------- timestamps

FORMATS = ["m%y%m%d%H%M%S", "%Y%m%d_%H%M%S", "img_%Y-%m-%d_%H-%M-%S", "cam04-%Y%m%d%H%M"]
times = st.datetimes(min_value=dt.datetime(2000, 1, 1), max_value=dt.datetime(2068, 12, 31))


@settings(max_examples=300, deadline=None)
@given(times, st.sampled_from(FORMATS), st.integers(0, 3), st.integers(0, 999))
def test_filename_time_round_trip_with_trailing_digits(t, fmt, n_digits, frac):
    from timelapse_velocity.frames import parse_filename_time

    t = t.replace(microsecond=0)
    if "%S" not in fmt:
        t = t.replace(second=0)
        n_digits = 0  # trailing digits are fractions of a second
    digits = f"{frac:03d}"[:n_digits]
    stem = t.strftime(fmt) + digits
    got = parse_filename_time(stem, fmt)
    expect = t + dt.timedelta(
        microseconds=round(int(digits) / 10 ** len(digits) * 1e6) if digits else 0
    )
    assert got == expect


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(st.tuples(times, st.integers(0, 999)), min_size=1, max_size=12),
    st.sampled_from(["Europe/Zurich", "UTC", "America/New_York"]),
)
def test_scan_times_agrees_with_parse_and_localize(items, tz):
    """The vectorised scan (frames._scan_filename_fast) and the per-file path give the same
    aware times and DST notes, including names in DST gaps and repeated hours."""
    from timelapse_velocity.frames import localize, parse_filename_time, scan_times

    fmt = "m%y%m%d%H%M%S"
    zi = zoneinfo.ZoneInfo(tz)
    stems = [t.strftime(fmt) + f"{ms:03d}" for t, ms in items]
    df = scan_times(
        [Path(f"/nowhere/{s}.jpg") for s in stems], timestamp="filename", fmt=fmt, timezone=tz
    )
    for stem, got, reason in zip(stems, df["time"], df["reason"]):
        want, note = localize(parse_filename_time(stem, fmt), zi)
        assert got == want, stem
        assert reason == note


# ----------------------------------------------------------------------------- config


def _toml_key(k: str) -> str:
    bare = k and all(c.isascii() and (c.isalnum() or c in "_-") for c in k)
    return k if bare else _toml_str(k)


def _toml_str(s: str) -> str:
    out = ['"']
    for c in s:
        if c in '"\\':
            out.append("\\" + c)
        elif ord(c) < 0x20 or ord(c) == 0x7F:
            out.append(f"\\u{ord(c):04x}")
        else:
            out.append(c)
    out.append('"')
    return "".join(out)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, (dt.datetime, dt.date, dt.time)):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def to_toml(doc: dict) -> str:
    """A small TOML writer: top-level tables of key = value (inline tables and arrays for
    nesting), top-level arrays of tables for lists of dicts, bare values first."""
    lines = []
    for sec, table in doc.items():
        if isinstance(table, list) and table and all(isinstance(t, dict) for t in table):
            for t in table:
                lines.append(f"[[{_toml_key(sec)}]]")
                lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in t.items()]
            continue
        if not isinstance(table, dict):
            lines.insert(0, f"{_toml_key(sec)} = {_toml_value(table)}")
            continue
        lines.append(f"[{_toml_key(sec)}]")
        lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def _known_keys() -> dict[str, list[str]]:
    from timelapse_velocity import config as c

    classes = {
        "project": c.ProjectSection,
        "images": c.ImagesSection,
        "camera": c.CameraSection,
        "pointcloud": c.PointcloudSection,
        "registration": c.RegistrationSection,
        "tracking": c.TrackingSection,
        "zones": c.ZonesSection,
        "validation": c.ValidationSection,
        "kinematics": c.KinematicsSection,
        "export": c.ExportSection,
        "compute": c.ComputeSection,
    }
    return {s: [f.name for f in dataclasses.fields(k)] for s, k in classes.items()}


KNOWN = _known_keys()
BASE = {
    "project": {"name": "p", "crs": "EPSG:2056", "output_dir": "out"},
    "images": {
        "dir": "images",
        "pattern": "*.jpg",
        "filename_time_format": "m%y%m%d%H%M%S",
        "timezone": "Europe/Zurich",
    },
    "camera": {
        "position": [2628620.6, 1104519.2, 2803.9],
        "azimuth_deg": 36.1,
        "pitch_deg": 7.8,
        "focal_length_mm": 4.7,
        "pixel_size_um": 5.6,
    },
    "pointcloud": {"path": "cloud.laz"},
    "validation": {"path": "survey.csv", "crs": "EPSG:21781"},
}

text = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=12)
scalars = (
    st.booleans()
    | st.integers(-(10**6), 10**6)
    | st.floats(allow_nan=True)
    | text
    | st.sampled_from(
        [
            "EPSG:2056",
            "7D",
            "12:00",
            "2022-06-06",
            "auto",
            "rgb",
            "sift",
            "klt",
            "p95",
            "*.jpg",
            "stable",
            "none",
            "",
        ]
    )
    | st.datetimes(min_value=dt.datetime(1900, 1, 1))
    | st.dates()
    | st.times()
)
values = st.recursive(
    scalars,
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(
            st.sampled_from(["E", "N", "H", "time", "x", "path", "crs"]) | text, inner, max_size=3
        )
    ),
    max_leaves=8,
)


@st.composite
def mutated_configs(draw):
    """The base config with random keys (known or not) set, deleted or replaced."""
    doc = {s: dict(t) for s, t in BASE.items()}
    for _ in range(draw(st.integers(1, 6))):
        sec = draw(st.sampled_from(sorted(KNOWN)) | text)
        table = doc.setdefault(sec, {})
        action = draw(st.sampled_from(["set", "set", "set", "delete", "replace"]))
        if action == "replace":
            doc[sec] = draw(values)
            continue
        if not isinstance(table, dict):
            continue
        key = draw(st.sampled_from(KNOWN.get(sec, ["x"])) | text)
        if action == "delete":
            table.pop(key, None)
        else:
            table[key] = draw(values)
    return doc


@st.composite
def arbitrary_configs(draw):
    return draw(
        st.dictionaries(
            st.sampled_from(sorted(KNOWN)) | text,
            st.dictionaries(text, values, max_size=4) | values,
            max_size=4,
        )
    )


def _check_load(tmp_path, doc):
    from timelapse_velocity.config import load_project

    src = to_toml(doc)
    try:
        parsed = tomllib.loads(src)
    except tomllib.TOMLDecodeError:
        assume(False)  # a writer limitation, not the property
    p = tmp_path / "project.toml"
    p.write_text(src, encoding="utf-8")
    for check in (False, True):
        try:
            load_project(p, check_files=check)
        except (ConfigError, InputError):
            pass  # the only allowed failures
    return parsed


@settings(
    max_examples=400,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(mutated_configs())
def test_mutated_config_loads_or_raises_config_error(tmp_path, doc):
    _check_load(tmp_path, doc)


@settings(
    max_examples=300,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(arbitrary_configs())
def test_arbitrary_toml_loads_or_raises_config_error(tmp_path, doc):
    _check_load(tmp_path, doc)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200))
def test_arbitrary_bytes_load_or_raise_config_error(tmp_path_factory, data):
    from timelapse_velocity.config import load_project

    p = tmp_path_factory.mktemp("bytes") / "project.toml"
    p.write_bytes(data)
    try:
        load_project(p, check_files=False)
    except (ConfigError, InputError):
        pass


def test_toml_writer_round_trips():
    doc = {
        "project": {"name": 'a "q" \\ \n', "n": 3, "x": 1.5, "b": True},
        "camera": {"position": [1.0, 2.0, 3.0], "t": dt.datetime(2022, 6, 6, 12, 0)},
        "validation": {"columns": {"E": "Y", "N": "X"}},
    }
    assert tomllib.loads(to_toml(doc)) == doc
