"""Bad-input matrix (issue 8): every messy input gives a clear error (file, key, expectation)
or a documented skip that is listed in the run summary and the report.

Fast tests build small scenes from the bundled sample (a few of its frames, a small LAS
written here); the registration-failure test runs the CLI up to ``register`` (slow).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from tables import grid_track_row  # tests/ is on sys.path

from timelapse_velocity.checks import check_project
from timelapse_velocity.config import load_project
from timelapse_velocity.errors import ConfigError, CRSError, InputError
from timelapse_velocity.frames import discover_frames, scan_times
from timelapse_velocity.pipeline import Context, read_state, run

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_data"
FMT = "m%y%m%d%H%M%S"

pytestmark = pytest.mark.skipif(
    not (SAMPLE / "project.toml").is_file(), reason="sample_data/ missing"
)

# a point near the sample camera (LV95) and the camera itself
CAM = (2628620.6, 1104519.2, 2803.9)


def sample_images(n: int) -> list[Path]:
    return sorted((SAMPLE / "images").glob("*.jpg"))[:n]


PROJECT = """
[project]
name = "bad-input"
crs = "EPSG:2056"
output_dir = "out"

[images]
dir = "images"
pattern = "*.jpg"
filename_time_format = "m%y%m%d%H%M%S"
timezone = "Europe/Zurich"
{images_extra}

[camera]
position = [2628620.6, 1104519.2, 2803.9]
azimuth_deg = 36.1
pitch_deg = 7.8
roll_deg = 0.0
focal_length_mm = 4.70
pixel_size_um = 5.600

[pointcloud]
path = "{cloud}"
{pc_extra}

[registration]
matcher = "sift"
iterations = {iterations}

[tracking]
grid_points = 300
batch_frames = 3

[zones]
path = "{zones}"
{extra}
"""


def make_scene(
    root: Path,
    n_images: int = 3,
    *,
    cloud: str = "uav_2022.laz",
    zones: str = "zones.gpkg",
    pc_extra: str = "",
    extra: str = "",
    iterations: int = 1,
    images_extra: str = "",
) -> Path:
    """A scene folder with ``n_images`` sample frames (copies), links to the sample cloud,
    zones and surveys; returns the project.toml path."""
    (root / "images").mkdir(parents=True, exist_ok=True)
    for p in sample_images(n_images):
        shutil.copy(p, root / "images" / p.name)
    for name in ("uav_2022.laz", "zones.gpkg", "survey.csv", "gnss.csv"):
        if not (root / name).exists():
            os.symlink(SAMPLE / name, root / name)
    toml = root / "project.toml"
    inputs = dict(cloud=cloud, zones=zones, pc_extra=pc_extra)
    toml.write_text(
        PROJECT.format(**inputs, extra=extra, iterations=iterations, images_extra=images_extra)
    )
    return toml


# ----------------------------------------------------------------------------- frames


def _bad_frames(img_dir: Path) -> dict[str, str]:
    """Add a zero-byte, a truncated and a non-image file -> {file name: expected reason}."""
    good = sample_images(1)[0].read_bytes()
    (img_dir / "m220607120000000.jpg").write_bytes(b"")
    (img_dir / "m220608120000000.jpg").write_bytes(good[: len(good) // 2])
    (img_dir / "m220609120000000.jpg").write_text("this is not an image\n")
    return {
        "m220607120000000.jpg": "empty file (0 bytes)",
        "m220608120000000.jpg": "truncated JPEG",
        "m220609120000000.jpg": "not a readable image",
    }


def test_zero_byte_truncated_and_non_image_frames_are_skipped_and_listed(tmp_path):
    toml = make_scene(tmp_path, 3)
    expected = _bad_frames(tmp_path / "images")
    project = load_project(toml)
    df = discover_frames(project.images)
    for name, reason in expected.items():
        row = df[df["path"].str.endswith(name)].iloc[0]
        assert not row["ok"] and row["frame"] == -1
        assert reason in row["reason"]
    assert (df["frame"] >= 0).sum() == 3  # the good frames stay usable

    # the frames stage lists them in its summary (-> run summary, CLI output, report)
    run(project, until="frames")
    summary = read_state(Context(project), "frames")["summary"]
    listed = {s["file"]: s["reason"] for s in summary["skipped"]}
    assert set(listed) == set(expected)
    for name, reason in expected.items():
        assert reason in listed[name]
    from timelapse_velocity.cli import format_summary

    text = format_summary({"frames": summary})
    assert "skipped frames: 3" in text and "m220607120000000.jpg: empty file" in text


def test_skipped_frames_appear_in_the_report(tmp_path):
    from timelapse_velocity.export.report import report_summary, write_report

    skipped = [
        {"file": "m220607120000000.jpg", "reason": "empty file (0 bytes)"},
        {"file": "m220608120000000.jpg", "reason": "truncated JPEG (no end-of-image marker)"},
    ]
    summary = report_summary(
        {"frames": {"n_usable": 3, "skipped": skipped}}, {}, pd.DataFrame(), pd.DataFrame()
    )
    write_report(tmp_path, summary=summary)
    md = (tmp_path / "report.md").read_text()
    for s in skipped:
        assert s["file"] in md and s["reason"] in md


def test_frame_of_a_different_size_is_skipped_with_both_sizes(tmp_path):
    import cv2

    toml = make_scene(tmp_path, 3)
    img = cv2.imread(str(sample_images(1)[0]))
    small = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2))
    cv2.imwrite(str(tmp_path / "images" / "m221231120000000.jpg"), small)
    df = discover_frames(load_project(toml).images)
    row = df[df["stem"] == "m221231120000000"].iloc[0]
    w, h = img.shape[1], img.shape[0]
    assert not row["ok"]
    assert row["reason"] == f"image size {w // 2}x{h // 2} differs from the series ({w}x{h})"
    # `check` samples first / middle / last frame and names the folder and both sizes
    rep = check_project(toml)
    assert any("different sizes" in e and str(tmp_path / "images") in e for e in rep.errors)


def test_duplicate_timestamp_keeps_first_and_skips_second(tmp_path):
    toml = make_scene(tmp_path, 2)
    first = sample_images(1)[0]
    # the same time written with one more trailing digit (…521 s and …5210 s)
    shutil.copy(first, tmp_path / "images" / f"{first.stem}0.jpg")
    df = discover_frames(load_project(toml).images)
    dup = df[~df["ok"]]
    assert len(dup) == 1
    assert dup["reason"].iloc[0] == "duplicate timestamp (an earlier file has the same time)"
    assert (df["frame"] >= 0).sum() == 2


def test_unparseable_timestamp_is_skipped_when_others_parse(tmp_path):
    toml = make_scene(tmp_path, 2)
    shutil.copy(sample_images(1)[0], tmp_path / "images" / "IMG_0001.jpg")
    df = discover_frames(load_project(toml).images)
    row = df[df["stem"] == "IMG_0001"].iloc[0]
    assert not row["ok"] and row["reason"].startswith("timestamp not parsed:")
    assert (df["frame"] >= 0).sum() == 2


def test_all_timestamps_unparseable_names_the_format_key(tmp_path):
    for n in ("IMG_0001.jpg", "IMG_0002.jpg"):
        (tmp_path / n).write_bytes(b"x")
    with pytest.raises(
        InputError,
        match=r"IMG_0001\.jpg \[images\.filename_time_format\].*"
        r"Expected names like m220606170502",
    ):
        scan_times(
            sorted(tmp_path.iterdir()), timestamp="filename", fmt=FMT, timezone="Europe/Zurich"
        )


def test_daylight_saving_change_inside_series(tmp_path):
    # local noon around the Oct 2022 change, plus a frame in the repeated hour and one in
    # the spring gap: real elapsed times, and notes (not skips) for the odd ones
    names = [
        "m220327023000000.jpg",
        "m221029120000000.jpg",
        "m221030023000000.jpg",
        "m221031120000000.jpg",
    ]
    paths = [tmp_path / n for n in names]
    for p in paths:
        p.write_bytes(b"")
    df = scan_times(paths, timestamp="filename", fmt=FMT, timezone="Europe/Zurich")
    utc = df["time"].dt.tz_convert("UTC")
    assert utc.iloc[1] == pd.Timestamp("2022-10-29 10:00", tz="UTC")  # CEST, UTC+2
    assert utc.iloc[3] == pd.Timestamp("2022-10-31 11:00", tz="UTC")  # CET, UTC+1
    assert (utc.iloc[3] - utc.iloc[1]) == pd.Timedelta(hours=49)
    assert "ambiguous local time" in df["reason"].iloc[2]
    assert utc.iloc[2] == pd.Timestamp("2022-10-30 00:30", tz="UTC")  # first occurrence
    assert "DST gap" in df["reason"].iloc[0]
    assert utc.iloc[0] == pd.Timestamp("2022-03-27 01:30", tz="UTC")  # shifted to 03:30 CEST
    assert df["time"].notna().all()  # none dropped


# ----------------------------------------------------------------------------- point clouds


def _write_las(
    path: Path, *, n: int = 50, rgb: bool = True, crs: str | None = "EPSG:2056", centre=CAM
):
    import laspy
    from pyproj import CRS

    header = laspy.LasHeader(point_format=7 if rgb else 6, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.floor(np.asarray(centre, float) - 1000)
    if crs:
        header.add_crs(CRS.from_user_input(crs))
    las = laspy.LasData(header)
    rng = np.random.default_rng(0)
    xyz = np.asarray(centre, float) + rng.uniform(-300, 300, (n, 3))
    if n:
        las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        if rgb:
            las.red = las.green = las.blue = np.full(n, 30000, np.uint16)
    las.write(str(path))
    return xyz


def test_las_without_colour(tmp_path):
    from timelapse_velocity.pointcloud import read_pointcloud

    p = tmp_path / "grey.las"
    _write_las(p, rgb=False)
    with pytest.raises(
        InputError,
        match=r"grey\.las \[pointcloud\.colour\]: the file has no RGB"
        r".*pointcloud\.colour = \"intensity\"",
    ):
        read_pointcloud(p, colour="rgb")
    assert len(read_pointcloud(p, colour="intensity")) == 50  # the documented way out


def test_empty_las(tmp_path):
    from timelapse_velocity.pointcloud import read_pointcloud

    p = tmp_path / "empty.las"
    _write_las(p, n=0)
    with pytest.raises(
        InputError,
        match=r"empty\.las \[pointcloud\.path\]: the point cloud is "
        r"empty \(0 points\)",
    ):
        read_pointcloud(p)


def test_las_without_crs_needs_pointcloud_crs(tmp_path):
    from timelapse_velocity.pointcloud import read_pointcloud

    p = tmp_path / "nocrs.las"
    xyz = _write_las(p, crs=None)
    with pytest.raises(CRSError, match=r"nocrs\.las \[pointcloud\.crs\]: the file carries no CRS"):
        read_pointcloud(p)
    pc = read_pointcloud(p, crs="EPSG:2056")  # with pointcloud.crs: accepted
    np.testing.assert_allclose(np.sort(pc.xyz[:, 0]), np.sort(xyz[:, 0]), atol=1e-3)


def test_las_without_crs_is_caught_by_check(tmp_path):
    _write_las(tmp_path / "nocrs.las", crs=None)
    toml = make_scene(tmp_path, 1, cloud="nocrs.las")
    rep = check_project(toml)
    assert any("nocrs.las [pointcloud.crs]: the file carries no CRS" in e for e in rep.errors)
    toml = make_scene(tmp_path, 1, cloud="nocrs.las", pc_extra='crs = "EPSG:2056"')
    rep = check_project(toml)
    assert not any("pointcloud" in e for e in rep.errors), rep.errors


def test_las_crs_differs_from_config_warns_and_file_wins(tmp_path):
    from timelapse_velocity.pointcloud import read_pointcloud

    p = tmp_path / "lv95.las"
    xyz = _write_las(p, crs="EPSG:2056")
    with pytest.warns(
        UserWarning,
        match=r"lv95\.las: the file's CRS 'EPSG:2056' differs from "
        r"the configured pointcloud\.crs 'EPSG:21781'; using "
        r"the file's CRS",
    ):
        pc = read_pointcloud(p, crs="EPSG:21781")
    # had the config won, E would have moved by ~2 000 000 m
    np.testing.assert_allclose(np.sort(pc.xyz[:, 0]), np.sort(xyz[:, 0]), atol=1e-3)


def test_point_cloud_that_does_not_cover_the_view(tmp_path):
    from timelapse_velocity.camera_config import approximate_camera
    from timelapse_velocity.pointcloud import check_camera_in_cloud, read_pointcloud

    # a cloud of another place, 20 km east: `check` and the register stage both refuse
    _write_las(tmp_path / "elsewhere.las", centre=(CAM[0] + 20000, CAM[1], CAM[2]))
    toml = make_scene(tmp_path, 1, cloud="elsewhere.las")
    rep = check_project(toml)
    assert any(
        "[camera.position]: the camera position (2628620.6, 1104519.2) lies outside "
        "the point cloud extent" in e
        for e in rep.errors
    ), rep.errors
    project = load_project(toml)
    cam = approximate_camera(project, 1024, 768)
    with pytest.raises(
        InputError,
        match=r"project\.toml \[camera\.position\].*outside the "
        r"point cloud extent",
    ):
        check_camera_in_cloud(cam, read_pointcloud(tmp_path / "elsewhere.las"), path=toml)


# ----------------------------------------------------------------------------- surveys


def _survey(tmp_path, rows, name="s.csv"):
    p = tmp_path / name
    p.write_text("point_id,time,E,N,H\n" + "".join(",".join(map(str, r)) + "\n" for r in rows))
    return p


GOOD = [
    ("P1", "2022-06-09T12:00:00+02:00", 2628639.47, 1104714.73, 2837.03),
    ("P1", "2022-07-01T12:00:00+02:00", 2628638.12, 1104713.17, 2835.32),
]


def test_survey_bad_rows_dropped_with_row_numbers(tmp_path):
    from timelapse_velocity.validation import SurveyRowWarning, read_survey

    p = _survey(
        tmp_path,
        GOOD
        + [
            ("P1", "yesterday", 2628638.0, 1104713.0, 2835.0),
            ("P2", "2022-07-01T12:00:00+02:00", "abc", 1104713.0, 2835.0),
        ],
    )
    with pytest.warns(
        SurveyRowWarning,
        match=r"s\.csv: 2 survey rows dropped: row 4: "
        r"unparseable time 'yesterday'; row 5: "
        r"non-numeric E 'abc'",
    ):
        s = read_survey(p, crs="EPSG:2056")
    assert len(s) == 2


def test_survey_all_rows_bad_is_an_error(tmp_path):
    from timelapse_velocity.validation import read_survey

    p = _survey(tmp_path, [("P1", "never", 1, 2, 3)])
    with pytest.raises(InputError, match=r"s\.csv \[validation\.path\]: no usable survey row"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            read_survey(p, crs="EPSG:2056")


def test_survey_without_crs_is_a_config_error(tmp_path):
    toml = make_scene(tmp_path, 1, extra='\n[validation]\npath = "survey.csv"\n')
    with pytest.raises(
        ConfigError, match=r"project\.toml \[validation\.crs\]: the survey file\'s CRS is required"
    ):
        load_project(toml)


def test_survey_in_wrong_units_names_column_and_hint(tmp_path):
    from timelapse_velocity.validation import read_survey

    km = [(r[0], r[1], r[2] / 1000, r[3] / 1000, r[4] / 1000) for r in GOOD]
    p = _survey(tmp_path, km)
    with pytest.raises(
        InputError,
        match=r"s\.csv \[validation\.crs\]: column E holds values "
        r"like 2628\.6.*the values look like km",
    ):
        read_survey(p, crs="EPSG:2056")
    # LV03 coordinates declared as LV95: outside LV95's area of use
    p = _survey(tmp_path, [(r[0], r[1], r[2] - 2e6, r[3] - 1e6, r[4]) for r in GOOD], "lv03.csv")
    with pytest.raises(
        InputError,
        match=r"lv03\.csv \[validation\.crs\]: column E holds "
        r"values like 628638",
    ):
        read_survey(p, crs="EPSG:2056")
    # swapped axes
    p = _survey(tmp_path, [(r[0], r[1], r[3], r[2], r[4]) for r in GOOD], "swap.csv")
    with pytest.raises(
        InputError,
        match=r"swap\.csv \[validation\.columns\.E\]: easting/"
        r"northing look swapped",
    ):
        read_survey(p, crs="EPSG:2056")


# ----------------------------------------------------------------------------- zones


def _moving_only_zones(path: Path):
    import geopandas as gpd
    import shapely

    gpd.GeoDataFrame(
        {"zone": ["moving"]},
        geometry=[shapely.box(CAM[0], CAM[1], CAM[0] + 500, CAM[1] + 500)],
        crs="EPSG:2056",
    ).to_file(path, driver="GPKG")


def test_zones_without_stable_polygon_check_reports_it(tmp_path):
    _moving_only_zones(tmp_path / "moving.gpkg")
    toml = make_scene(tmp_path, 1, zones="moving.gpkg")
    rep = check_project(toml)
    assert any("moving.gpkg: [zones.field] has no 'stable' polygon" in e for e in rep.errors)


def _tracks(moving: bool, n=60, frames=4, seed=0):
    rng = np.random.default_rng(seed)
    t0 = pd.Timestamp("2022-06-06 12:00", tz="UTC")
    rows = []
    for tid in range(n):
        mv = moving and tid < n // 2
        e0 = CAM[0] + (rng.uniform(10, 90) if mv else rng.uniform(300, 500))
        n0 = CAM[1] + rng.uniform(10, 90)
        for f in range(frames):
            d = 0.05 * 7 * f if mv else 0.0
            eps = rng.normal(0, 0.003, 3)
            rows.append(
                grid_track_row(
                    tid,
                    f,
                    t0 + pd.Timedelta(days=7 * f),
                    x=float(tid),
                    y=1.0,
                    E=e0 + d + eps[0],
                    N=n0 + eps[1],
                    H=2800 + eps[2],
                    range_m=150.0,
                    sigma_m=0.01,
                    valid=True,
                    quality=1.0,
                    flags=0,
                )
            )
    return pd.DataFrame(rows)


def test_zones_without_stable_polygon_kinematics_falls_back_or_errors(tmp_path):
    import geopandas as gpd
    import shapely

    from timelapse_velocity.kinematics import compute_velocities

    z = gpd.GeoDataFrame(
        {"zone": ["moving"]},
        geometry=[shapely.box(CAM[0], CAM[1], CAM[0] + 100, CAM[1] + 100)],
        crs="EPSG:2056",
    )
    k = compute_velocities(_tracks(True, n=200), z, zones_path="moving.gpkg")
    assert k.settings["lod_zone_source"] == "derived"
    lod = k.lod.loc[k.lod["interval"] == "all", "lod_m_per_day"].iloc[0]
    assert 0 < lod < 0.01  # from the still half (noise 3 mm / 7 d)
    with pytest.raises(InputError, match=r"moving\.gpkg.*zones\.path.*stable"):
        everything = _tracks(False, n=40).assign(E=lambda d: d["E"] + 0.3 * d["frame"])
        compute_velocities(
            everything,
            z.assign(
                geometry=[shapely.box(CAM[0] - 1e4, CAM[1] - 1e4, CAM[0] + 1e4, CAM[1] + 1e4)]
            ),
            zones_path="moving.gpkg",
        )


# ----------------------------------------------------------------------------- registration


@pytest.mark.slow
def test_registration_without_matches_fails_clearly_with_diagnostic(tmp_path):
    """A blank grey reference frame: RegistrationError, a diagnostic image, exit code 1."""
    import cv2

    # the grey frame is named as the reference (an unnamed one would skip it: it is flagged fog)
    toml = make_scene(tmp_path, 2, iterations=1, images_extra='reference = "m220601120000000"')
    ref = sample_images(1)[0]
    h, w = cv2.imread(str(ref)).shape[:2]
    grey = np.full((h, w, 3), 128, np.uint8)
    cv2.imwrite(str(tmp_path / "images" / "m220601120000000.jpg"), grey)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "timelapse_velocity.cli",
            "run",
            str(toml),
            "-q",
            "--until",
            "register",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 1, r.stderr
    assert r.stderr.startswith("error: ")
    assert "match" in r.stderr.lower() or "inlier" in r.stderr.lower(), r.stderr
    diag = list((tmp_path / "out" / "figures" / "registration").glob("*.png"))
    assert diag, "no diagnostic image written into out/figures/registration/"
    assert not (tmp_path / "out" / "work" / "camera.json").exists()
    assert read_state(Context(load_project(toml)), "register") is None


# ----------------------------------------------------------------------------- safety

PACKAGE = REPO / "core" / "timelapse_velocity"


def _package_calls():
    """(file, line, ast.Call) for every call in the package source."""
    import ast

    for f in sorted(PACKAGE.rglob("*.py")):
        tree = ast.parse(f.read_text(encoding="utf-8"), filename=str(f))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call):
                yield f, node.lineno, node


def _dotted(func) -> str:
    import ast

    parts = []
    while isinstance(func, ast.Attribute):
        parts.append(func.attr)
        func = func.value
    parts.append(func.id if isinstance(func, ast.Name) else "<expr>")  # x.f().eval() is a method
    return ".".join(reversed(parts))


def _kw(call, name):
    import ast

    for k in call.keywords:
        if k.arg == name:
            return k.value.value if isinstance(k.value, ast.Constant) else "<expr>"
    return None


def test_every_torch_load_is_weights_only():
    """AST scan (strings such as the help text quoting weights_only=False do not count)."""
    loads = [(f, ln, c) for f, ln, c in _package_calls() if _dotted(c.func) == "torch.load"]
    assert len(loads) >= 2  # PIPs++ loader + weights loader
    bad = [
        f"{f.relative_to(REPO)}:{ln}" for f, ln, c in loads if _kw(c, "weights_only") is not True
    ]
    assert bad == [], f"torch.load without weights_only=True: {bad}"


def test_no_pickle_eval_exec_or_shell_in_the_package():
    import ast

    bad = []
    for f in sorted(PACKAGE.rglob("*.py")):
        tree = ast.parse(f.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            where = f"{f.relative_to(REPO)}:{getattr(node, 'lineno', 0)}"
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                mods = [a.name for a in node.names] + (
                    [node.module] if isinstance(node, ast.ImportFrom) and node.module else []
                )
                for m in mods:
                    if m.split(".")[0] in (
                        "pickle",
                        "cPickle",
                        "dill",
                        "shelve",
                        "marshal",
                        "cloudpickle",
                        "joblib",
                    ):
                        bad.append(f"{where} imports {m}")
            if isinstance(node, ast.Call):
                name = _dotted(node.func)
                if name in (
                    "eval",
                    "exec",
                    "compile",
                    "__import__",
                    "os.system",
                    "os.popen",
                    "pd.read_pickle",
                    "pandas.read_pickle",
                    "np.loads",
                ):
                    bad.append(f"{where} calls {name}")
                if _kw(node, "shell") not in (None, False):
                    bad.append(f"{where} passes shell={_kw(node, 'shell')}")
                if _kw(node, "allow_pickle") not in (None, False):
                    bad.append(f"{where} passes allow_pickle={_kw(node, 'allow_pickle')}")
                if name.endswith("yaml.load") or name == "yaml.unsafe_load":
                    bad.append(f"{where} calls {name}")
    assert bad == [], bad


class _Payload:
    """Pickled object whose unpickling would create a marker file (code execution)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


def _malicious_checkpoint(path: Path, marker: Path):
    torch = pytest.importorskip("torch")
    torch.save({"model_state_dict": {"w": torch.zeros(2)}, "evil": _Payload(marker)}, path)
    assert path.stat().st_size > 0 and not marker.exists()


def test_malicious_pickle_is_refused_by_the_pips2_loader(tmp_path):
    from timelapse_velocity.tracking.pips2.checkpoint import load_pips2

    ckpt, marker = tmp_path / "model-000200000.pth", tmp_path / "PWNED"
    _malicious_checkpoint(ckpt, marker)
    with pytest.raises(
        InputError,
        match=r"model-000200000\.pth \[tracking\.checkpoint\]: cannot "
        r"load as a weights-only checkpoint",
    ):
        load_pips2(ckpt)
    assert not marker.exists()


def test_malicious_pickle_is_refused_by_the_weights_loader(tmp_path, monkeypatch):
    from timelapse_velocity.errors import DependencyError
    from timelapse_velocity.weights import WEIGHTS, checkpoints_dir, load_weights

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    key = sorted(WEIGHTS)[0]
    target = checkpoints_dir() / WEIGHTS[key].cache_name
    target.parent.mkdir(parents=True)
    marker = tmp_path / "PWNED"
    _malicious_checkpoint(target, marker)
    with pytest.raises(DependencyError, match=r"cannot read model weights"):
        load_weights(key)
    assert not marker.exists()


def test_project_file_cannot_execute_code(tmp_path):
    """project.toml is data: TOML only, no includes, no interpolation, no expressions."""
    marker = tmp_path / "PWNED"
    for payload in (
        f'name = __import__("os").system("touch {marker}")',
        f'name = "$(touch {marker})"\n[images]\ndir = "`touch {marker}`"',
        f'!!python/object/apply:os.system ["touch {marker}"]',
    ):
        toml = tmp_path / "project.toml"
        toml.write_text("[project]\n" + payload + "\n")
        try:
            load_project(toml, check_files=False)
        except InputError:
            pass
        assert not marker.exists()


def test_paths_from_config_stay_paths(tmp_path):
    """Shell metacharacters in a configured path are part of the file name, nothing else."""
    marker = tmp_path / "PWNED"
    odd = "images; touch PWNED $(touch PWNED) `touch PWNED` | rm -rf x"
    (tmp_path / odd).mkdir()
    shutil.copy(sample_images(1)[0], tmp_path / odd / sample_images(1)[0].name)
    toml = make_scene(tmp_path, 1).parent / "project.toml"
    toml.write_text(toml.read_text().replace('dir = "images"', f'dir = "{odd}"'))
    project = load_project(toml, check_files=False)
    assert project.images.dir == tmp_path / odd
    df = discover_frames(project.images)
    assert Path(df["path"].iloc[0]).parent == tmp_path / odd
    assert not marker.exists()
