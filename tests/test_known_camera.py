"""[camera] file: a known camera replaces the registration (issue 18, item 3)."""

from __future__ import annotations

import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from timelapse_velocity.camera import Camera
from timelapse_velocity.camera_config import given_camera
from timelapse_velocity.config import load_project
from timelapse_velocity.errors import ConfigError, InputError, MissingFileError
from timelapse_velocity.pipeline import Context, fingerprint

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"
TRUTH = {
    "width": 1024,
    "height": 768,
    "K": [[800.0, 0, 518.8], [0, 800.0, 378.4], [0, 0, 1]],
    "dist": [-0.05, 0.01, 0, 0, 0],
    "C": [2628620.0, 1104520.0, 2800.0],
    "R": Camera.from_pose(1024, 768, (0, 0, 0), 33.6, 8.8, 0.5, 800.0).R.tolist(),
}


def _project(tmp_path, camera: dict | str | None, extra=""):
    (tmp_path / "images").mkdir(exist_ok=True)
    if camera is not None:
        text = camera if isinstance(camera, str) else json.dumps(camera)
        (tmp_path / "cam.json").write_text(text)
    (tmp_path / "c.laz").write_bytes(b"")
    (tmp_path / "project.toml").write_text(
        '[camera]\nfile = "cam.json"\n' + extra + '[pointcloud]\npath = "c.laz"\n'
    )
    return load_project(tmp_path / "project.toml")


def test_given_camera_reads_the_file_without_position_or_focal(tmp_path):
    p = _project(tmp_path, {**TRUTH, "rmse_px": 0.4, "crs": "EPSG:2056"})
    cam, meta = given_camera(p, 1024, 768)
    np.testing.assert_allclose(cam.K, TRUTH["K"], atol=1e-12)
    np.testing.assert_allclose(cam.R, TRUTH["R"], atol=1e-12)
    assert meta["rmse_px"] == 0.4


@pytest.mark.parametrize(
    "change, words",
    [
        ({"width": 2048, "height": 1536}, "2048x1536 px images, the images are 1024x768 px"),
        ({"R": [[1, 0, 0], [0, 1, 0], [0, 0, 2]]}, "rotation matrix"),
        ({"K": [[-800.0, 0, 500], [0, 800.0, 380], [0, 0, 1]]}, "positive focal"),
        ({"crs": "EPSG:21781"}, "in EPSG:21781, the project in EPSG:2056"),
    ],
)
def test_given_camera_errors_name_the_file_and_what_is_wrong(tmp_path, change, words):
    p = _project(tmp_path, {**TRUTH, **change})
    with pytest.raises(InputError, match=words) as exc:
        given_camera(p, 1024, 768)
    assert "cam.json" in str(exc.value) and "[camera.file]" in str(exc.value)


def test_missing_or_invalid_camera_file(tmp_path):
    with pytest.raises(MissingFileError, match=r"cam.json.*|camera.file"):
        _project(tmp_path, None)
    p = _project(tmp_path, "{not json")
    with pytest.raises(InputError, match="cam.json.*cannot read camera JSON"):
        given_camera(p, 1024, 768)
    p = _project(tmp_path, {"width": 1024, "height": 768})
    with pytest.raises(InputError, match="cam.json.*missing key 'K'"):
        given_camera(p, 1024, 768)


def test_registration_still_needs_a_position_without_a_file(tmp_path):
    (tmp_path / "c.laz").write_bytes(b"")
    (tmp_path / "project.toml").write_text(
        '[camera]\nfocal_px = 800\n[pointcloud]\npath = "c.laz"\n'
    )
    with pytest.raises(ConfigError, match=r"camera.position.*file = \"camera.json\""):
        load_project(tmp_path / "project.toml", check_files=False)


def test_register_fingerprint_follows_the_file_content(tmp_path):
    p = _project(tmp_path, TRUTH)
    ctx = Context(p)
    f0 = fingerprint(ctx, "register")
    path = tmp_path / "cam.json"
    st = path.stat()
    text = path.read_text().replace("518.8", "518.9")  # same size
    path.write_text(text)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))  # same time
    assert path.stat().st_size == st.st_size
    assert fingerprint(ctx, "register") != f0


@pytest.mark.slow
def test_sample_with_its_true_camera_skips_registration(tmp_path):
    """The sample with ``[camera] file`` = its true camera: no matching, work/camera.json is
    that camera, and the moving-zone velocities are as good as with registration (measured:
    median -1.2 % vs truth given, -1.8 % registered; median |error| 0.0140 vs 0.0142 m/day)."""
    if not (SAMPLE / "project.toml").is_file():
        pytest.skip("sample_data/ is missing")
    from timelapse_velocity.pipeline import run, run_summary
    from timelapse_velocity.sample.demo import compare_with_truth

    scene = tmp_path / "scene"
    shutil.copytree(SAMPLE, scene, ignore=shutil.ignore_patterns("out"))
    shutil.copy(scene / "truth" / "camera.json", scene / "known.json")
    toml = (scene / "project.toml").read_text()
    (scene / "project.toml").write_text(
        toml.replace('distortion = "auto"', 'distortion = "auto"\nfile = "known.json"')
    )
    project = load_project(scene / "project.toml")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run(project)
    reg = run_summary(project)["register"]
    assert reg["camera_source"] == "given" and "n_matches" not in reg
    assert not (project.output_dir / "figures" / "registration").exists()  # no matching
    truth = Camera.load_json(scene / "truth" / "camera.json")
    got = Camera.load_json(project.work_dir / "camera.json")
    for a in ("K", "R", "C", "dist"):
        np.testing.assert_allclose(getattr(got, a), getattr(truth, a), rtol=0, atol=1e-9)
    meta = json.loads((project.work_dir / "camera.json").read_text())
    assert meta["source"] == "given" and meta["camera_file"].endswith("known.json")
    assert "given (known.json), not registered" in (project.output_dir / "report.md").read_text()
    c = compare_with_truth(scene, project.output_dir)
    assert abs(c["median_error_pct"]) < 5.0  # registered: -1.8 %
    assert c["median_abs_error_m_per_day"] < 0.016  # registered: 0.0142 m/day
