"""The plugin zip in a fresh QGIS profile, driven by ``qgis_process.bin`` (QGIS 3.22's
``qgis_process`` wrapper passes a flag 3.22 rejects; the .bin is the executable).

The zip from scripts/build_plugin.py is unzipped into <profile>/python/plugins/, enabled
with ``qgis_process.bin plugins enable``, then algorithms run with the core in the venv's
Python (TIMELAPSE_VELOCITY_PYTHON): QGIS's own Python has only the plugin and its vendored
core, as on a user's machine. Skipped without qgis_process.bin.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.qgis, pytest.mark.slow]
QGIS_PROCESS = shutil.which("qgis_process.bin") or "/usr/bin/qgis_process.bin"
if not os.access(QGIS_PROCESS, os.X_OK):
    pytest.skip("qgis_process.bin not found (install Debian's qgis)", allow_module_level=True)

from test_export_gpkg import make_frames  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
from build_plugin import PLUGIN, build_plugin, plugin_version  # noqa: E402


@pytest.fixture(scope="module")
def profile(tmp_path_factory):
    """A fresh QGIS config root with the built zip installed and the plugin enabled."""
    root = tmp_path_factory.mktemp("qgis_config")
    zip_path = build_plugin(root / "dist")
    assert zip_path.name == f"{PLUGIN}-{plugin_version()}.zip"
    with zipfile.ZipFile(zip_path) as zf:
        names = zf.namelist()
        assert {n.split("/")[0] for n in names} == {PLUGIN}
        for need in (
            "metadata.txt",
            "LICENSE",
            "icon.png",
            "__init__.py",
            "plugin.py",
            "ext/timelapse_velocity/pipeline/runner.py",
            "ext/timelapse_velocity/styles/velocities.qml",
        ):
            assert f"{PLUGIN}/{need}" in names, need
        plugins = root / "profiles" / "default" / "python" / "plugins"
        plugins.mkdir(parents=True)
        zf.extractall(plugins)
    env = qgis_env(root)
    r = subprocess.run(
        [QGIS_PROCESS, "plugins", "enable", PLUGIN],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    return root


def qgis_env(root, **extra):
    """Environment of a user's QGIS: headless, the fresh profile, no venv on PYTHONPATH."""
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("PYTHONPATH", "VIRTUAL_ENV", "TIMELAPSE_VELOCITY_PYTHON")
    }
    env.update(
        QT_QPA_PLATFORM="offscreen",
        QGIS_CUSTOM_CONFIG_PATH=str(root),
        XDG_RUNTIME_DIR=str(root),
        **extra,
    )
    return env


def qgis_process(root, *args, **env):
    return subprocess.run(
        [QGIS_PROCESS, *args],
        env=qgis_env(root, **env),
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_zip_plugin_loads_in_a_fresh_profile(profile):
    r = qgis_process(profile, "plugins")
    assert r.returncode == 0, r.stderr
    assert f"* {PLUGIN}" in r.stdout  # '*': loaded and providing a Processing provider
    r = qgis_process(profile, "list")
    assert r.returncode == 0
    provided = "runproject registercamera track computevelocities validatesurvey exportrasters "
    for alg in (provided + "loadresults").split():
        assert f"timelapsevelocity:{alg}" in r.stdout


def test_export_rasters_through_qgis_process(profile, tmp_path):
    t3, vel = make_frames(n_tracks=3, n_frames=6)
    vel.to_parquet(tmp_path / "velocities.parquet")
    r = qgis_process(
        profile,
        "--json",
        "run",
        "timelapsevelocity:exportrasters",
        "--",
        f"VELOCITIES={tmp_path / 'velocities.parquet'}",
        "CRS=EPSG:2056",
        "RESOLUTION=4",
        f"OUTPUT_FOLDER={tmp_path / 'r'}",
        TIMELAPSE_VELOCITY_PYTHON=sys.executable,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    results = json.loads(r.stdout[r.stdout.index("{") :])["results"]
    assert results["N_MONTHS"] == 2
    import rasterio

    with rasterio.open(tmp_path / "r" / "velocity_2022-07.tif") as ds:
        assert ds.res == (4.0, 4.0) and ds.crs.to_epsg() == 2056
        band = ds.read(1)
    assert np.nanmax(band) == pytest.approx(np.linalg.norm([0.2, -0.1, -0.01]) / 7, rel=1e-5)


def test_core_error_exits_1_with_the_clean_message(profile, tmp_path):
    bad = tmp_path / "project.toml"
    bad.write_text('[project]\nname = "x"\nouput_dir = "out"\n')
    r = qgis_process(
        profile,
        "run",
        "timelapsevelocity:runproject",
        "--",
        f"PROJECT={bad}",
        TIMELAPSE_VELOCITY_PYTHON=sys.executable,
    )
    assert r.returncode == 1
    assert "project.ouput_dir" in r.stdout + r.stderr


def test_missing_packages_give_the_pip_command(profile, tmp_path):
    """QGIS's own Python (Debian) lacks OpenCV, laspy, ...: the algorithm says what to
    install instead of crashing; the vendored core is found under ext/."""
    probe = subprocess.run(
        ["/usr/bin/python3", "-c", "import cv2, laspy, pyogrio"], capture_output=True
    )
    if probe.returncode == 0:
        pytest.skip("the system Python has the core's packages; nothing is missing")
    t3, vel = make_frames()
    vel.to_parquet(tmp_path / "v.parquet")
    r = qgis_process(
        profile,
        "run",
        "timelapsevelocity:exportrasters",
        "--",
        f"VELOCITIES={tmp_path / 'v.parquet'}",
    )
    out = r.stdout + r.stderr
    assert r.returncode == 1, out[-2000:]
    assert "-m pip install --user" in out and "opencv-python-headless" in out
