"""Shared fixtures: paths of the bundled sample scene and the real Grabengufer data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_data"
SHARED = Path(os.environ.get("TLV_SHARED", REPO.parent / "shared"))
REAL = Path(os.environ.get("TLV_REAL_DATA", SHARED / "real" / "grabengufer_wcam04"))

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def sample_dir() -> Path:
    if not (SAMPLE / "project.toml").is_file():
        pytest.skip(
            "sample_data/ is missing; regenerate with `timelapse-velocity sample sample_data`"
        )
    return SAMPLE


@pytest.fixture(scope="session")
def real_dir() -> Path:
    if not (REAL / "images").is_dir():
        pytest.skip(f"real Grabengufer data not found at {REAL} (set TLV_REAL_DATA)")
    return REAL


#: fixtures whose tests take the marker of the same concept, so that ``-m "not real"`` or
#: ``-m "not qgis"`` leaves out every test that needs them
FIXTURE_MARKERS = {"real_dir": "real", "qgis_app": "qgis"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        for fixture, marker in FIXTURE_MARKERS.items():
            if fixture in getattr(item, "fixturenames", ()):
                item.add_marker(getattr(pytest.mark, marker))


# --- QGIS: one QgsApplication per test session (two in one process crash at exit) --------
QGIS_PLUGINS = Path("/usr/share/qgis/python/plugins")  # Debian: processing lives here
PLUGIN_DIR = REPO / "qgis_plugin"


@pytest.fixture(scope="session")
def qgis_app(tmp_path_factory):
    """QgsApplication (headless, fresh profile) + Processing; layers removed before exit."""
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    qgis_core = pytest.importorskip(
        "qgis.core", reason="QGIS Python bindings (Debian python3-qgis) are not importable"
    )
    import sys

    os.environ["QGIS_CUSTOM_CONFIG_PATH"] = str(tmp_path_factory.mktemp("qgis_profile"))
    for p in (str(QGIS_PLUGINS), str(PLUGIN_DIR)):
        if p not in sys.path:
            sys.path.append(p)
    app = qgis_core.QgsApplication([], False)
    app.initQgis()
    from processing.core.Processing import Processing

    Processing.initialize()
    yield app
    qgis_core.QgsProject.instance().removeAllMapLayers()
    qgis_core.QgsProject.instance().clear()
    app.exitQgis()


@pytest.fixture(scope="session")
def plugin(qgis_app):
    """The plugin, loaded once (its provider registered) for the session."""
    import timelapse_velocity_qgis

    p = timelapse_velocity_qgis.classFactory(None)
    p.initProcessing()
    yield p
    p.unload()
