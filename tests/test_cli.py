"""`timelapse-velocity check` messages and exit codes on broken projects."""

from __future__ import annotations

import shutil

import laspy
import numpy as np
import pytest

from timelapse_velocity.cli import main


@pytest.fixture
def scene(sample_dir, tmp_path):
    """A light copy of the sample scene (images linked, not copied)."""
    d = tmp_path / "scene"
    d.mkdir()
    for p in sample_dir.iterdir():
        if p.name in ("out",):
            continue
        (d / p.name).symlink_to(p, target_is_directory=p.is_dir())
    (d / "project.toml").unlink()
    shutil.copy(sample_dir / "project.toml", d / "project.toml")
    return d


def edit(d, old, new):
    p = d / "project.toml"
    text = p.read_text()
    assert old in text, old
    p.write_text(text.replace(old, new, 1))
    return p


def test_check_passes_on_the_sample(scene, capsys):
    assert main(["check", str(scene / "project.toml")]) == 0
    out = capsys.readouterr().out
    assert "camera position inside the point cloud extent" in out


def test_missing_image_folder(scene, capsys):
    p = edit(scene, 'dir = "images"', 'dir = "images_missing"')
    assert main(["check", str(p)]) == 1
    err = capsys.readouterr().err
    assert "[images.dir]" in err and "images_missing" in err and "not found" in err


def test_unparseable_timestamp_format(scene, capsys):
    p = edit(scene, 'filename_time_format = "m%y%m%d%H%M%S"', 'filename_time_format = "IMG_%Y%m%d"')
    assert main(["check", str(p)]) == 1
    err = capsys.readouterr().err
    assert "[images.filename_time_format]" in err and "IMG_%Y%m%d" in err


def test_unknown_crs(scene, capsys):
    p = edit(scene, 'crs = "EPSG:21781"', 'crs = "EPSG:123456789"')
    assert main(["check", str(p)]) == 1
    err = capsys.readouterr().err
    assert "[validation.crs]" in err and "unknown CRS" in err


def test_las_without_colour(scene, capsys):
    las = laspy.create(point_format=0, file_version="1.4")
    xyz = np.array([[2628700.0, 1104600.0, 2850.0], [2628800.0, 1104700.0, 2870.0]])
    las.header.offsets = xyz.min(axis=0)
    las.header.scales = [0.001] * 3
    las.x, las.y, las.z = xyz.T
    import pyproj

    las.header.add_crs(pyproj.CRS("EPSG:2056"))
    las.write(str(scene / "grey.las"))
    p = edit(scene, 'path = "uav_2022.laz"', 'path = "grey.las"')
    assert main(["check", str(p)]) == 1
    err = capsys.readouterr().err
    assert "[pointcloud.colour]" in err and "no RGB" in err and "grey.las" in err


def test_camera_outside_the_point_cloud(scene, capsys):
    text = (scene / "project.toml").read_text()
    import re

    p = scene / "project.toml"
    p.write_text(re.sub(r"position = \[[^\]]*\]", "position = [2600000.0, 1200000.0, 500.0]", text))
    assert main(["check", str(p)]) == 1
    err = capsys.readouterr().err
    assert "[camera.position]" in err and "outside the point cloud extent" in err


def test_usage_error_exit_code():
    with pytest.raises(SystemExit) as ei:
        main(["run"])
    assert ei.value.code == 2


def test_python_dash_m_runs_the_command(scene):
    """``python -m timelapse_velocity check`` = ``timelapse-velocity check``: same exit code,
    same message for a project with a missing image folder."""
    import subprocess
    import sys

    text = (scene / "project.toml").read_text().replace('dir = "images"', 'dir = "no_such_dir"')
    (scene / "project.toml").write_text(text)
    r = subprocess.run(
        [sys.executable, "-m", "timelapse_velocity", "check", str(scene / "project.toml")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == main(["check", str(scene / "project.toml")]) != 0
    assert "[images.dir]" in r.stderr + r.stdout and "not found" in r.stderr + r.stdout
