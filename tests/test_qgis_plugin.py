"""The QGIS plugin in a real QGIS (3.22): provider registration, algorithms through
``processing.run``, styled / time-enabled result layers, the external-interpreter worker.

Skipped when ``qgis.core`` cannot be imported (install Debian's python3-qgis; the venv must
be made with --system-site-packages). QGIS starts once per session, headless.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.qgis, pytest.mark.slow]
os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
qgis_core = pytest.importorskip(
    "qgis.core", reason="QGIS Python bindings (Debian python3-qgis) are not importable"
)

from test_export_gpkg import make_frames, overall_lod  # noqa: E402  (tests/ is on sys.path)

REPO = Path(__file__).resolve().parents[1]
PLUGIN_DIR = REPO / "qgis_plugin"
QGIS_PLUGINS = Path("/usr/share/qgis/python/plugins")  # Debian: processing lives here
ALGORITHM_IDS = {
    f"timelapsevelocity:{n}"
    for n in "runproject registercamera track computevelocities validatesurvey exportrasters "
    "loadresults".split()
}
TZ = "Europe/Zurich"


def run_alg(alg_id, params, feedback=None):
    """processing.run with our own context (so the loaded layers can be inspected)."""
    import processing

    ctx = qgis_core.QgsProcessingContext()
    ctx.setProject(qgis_core.QgsProject.instance())
    fb = feedback or qgis_core.QgsProcessingFeedback()
    return processing.run(alg_id, params, context=ctx, feedback=fb), ctx


def expected_velocity(tid: int) -> float:
    """make_frames: track ``tid`` moves (0.1 tid, -0.05 tid, -0.01) m per 7-day step -> m/day."""
    return float(np.linalg.norm([0.1 * tid, -0.05 * tid, -0.01]) / 7.0)


@pytest.fixture(scope="session")
def run_outputs(tmp_path_factory):
    """A run's output folder written with the core's exporters: velocities.gpkg (3 tracks x
    5 intervals, 2022-06-06 .. 2022-07-11) and rasters/ (June, July, mean)."""
    from timelapse_velocity.export.gpkg import write_gpkg
    from timelapse_velocity.export.rasters import write_monthly_rasters

    out = tmp_path_factory.mktemp("run") / "out"
    t3, vel = make_frames(n_tracks=3, n_frames=6)
    lod = overall_lod(vel, n_points=5, method="p95")
    write_gpkg(out / "velocities.gpkg", vel, t3, lod, None, crs="EPSG:2056")
    write_monthly_rasters(out / "rasters", vel, resolution_m=5.0, crs="EPSG:2056")
    vel.to_parquet(out / "velocities.parquet")
    return out


def test_provider_registers_once_and_unloads(qgis_app):
    import timelapse_velocity_qgis

    reg = qgis_core.QgsApplication.processingRegistry()
    p = timelapse_velocity_qgis.classFactory(None)
    p.initProcessing()
    p.initGui()  # desktop calls both; must not register twice
    ours = [pr for pr in reg.providers() if pr.id() == "timelapsevelocity"]
    assert len(ours) == 1
    assert {a.id() for a in ours[0].algorithms()} == ALGORITHM_IDS
    assert p.missing == []  # the venv has every requirement
    p.unload()
    assert reg.providerById("timelapsevelocity") is None
    assert reg.algorithmById("timelapsevelocity:runproject") is None


def test_install_hint_names_the_pip_command():
    from timelapse_velocity_qgis import deps

    missing = [
        ("cv2", "opencv-python-headless", "ImportError: no cv2"),
        ("laspy", "laspy[lazrs]", "ImportError: no laspy"),
    ]
    cmd = deps.install_command(missing)
    assert cmd.endswith('-m pip install --user opencv-python-headless "laspy[lazrs]"')
    hint = deps.install_hint(missing)
    assert "cv2, laspy" in hint and "TIMELAPSE_VELOCITY_PYTHON" in hint
    assert deps.missing_dependencies(load=False) == []


def test_load_results_styled_and_time_enabled(plugin, run_outputs):
    res, ctx = run_alg("timelapsevelocity:loadresults", {"RESULTS_FOLDER": str(run_outputs)})
    assert len(ctx.layersToLoadOnCompletion()) == 6  # the GUI adds these to the project
    # processing.run takes the result layers out of the context and hands them out
    layers = {lyr.name(): lyr for lyr in res["LAYERS"]}
    assert set(layers) == {
        "velocity_2022-06",
        "velocity_2022-07",
        "velocity_mean",
        "tracks",
        "vectors",
        "velocities",
    }
    v = layers["velocities"]
    assert v.featureCount() == 15 and v.crs().authid() == "EPSG:2056"
    r = v.renderer()
    assert isinstance(r, qgis_core.QgsGraduatedSymbolRenderer)
    assert r.classAttribute() == "v3d_m_per_day" and len(r.ranges()) >= 3
    for name in ("velocities", "vectors", "tracks"):
        tp = layers[name].temporalProperties()
        assert tp.isActive(), name
        assert (
            tp.mode()
            == qgis_core.QgsVectorLayerTemporalProperties.ModeFeatureDateTimeStartAndEndFromFields
        )
        assert (tp.startField(), tp.endField()) == ("t_start", "t_end")
    # arrows: a marker line whose marker angle is data-defined by azimuth_deg
    sym = layers["vectors"].renderer().symbols(qgis_core.QgsRenderContext())[0]
    texts = []
    for i in range(sym.symbolLayerCount()):
        sl = sym.symbolLayer(i)
        subs = [sl.subSymbol()] if sl.subSymbol() else []
        for s in subs:
            props = s.symbolLayer(0).dataDefinedProperties()
            texts += [
                props.property(k).expressionString() or props.property(k).field()
                for k in props.propertyKeys()
            ]
        props = sl.dataDefinedProperties()
        texts += [
            props.property(k).expressionString() or props.property(k).field()
            for k in props.propertyKeys()
        ]
    assert any("azimuth_deg" in t for t in texts), texts
    # monthly rasters: fixed month range in the rasters' time zone, one colour range
    june = layers["velocity_2022-06"].temporalProperties()
    assert (
        june.isActive()
        and june.mode() == qgis_core.QgsRasterLayerTemporalProperties.ModeFixedTemporalRange
    )
    rng = june.fixedTemporalRange()
    assert rng.begin().toUTC().toString("yyyy-MM-ddTHH:mm") == "2022-05-31T22:00"
    assert rng.end().toUTC().toString("yyyy-MM-ddTHH:mm") == "2022-06-30T22:00"
    assert not layers["velocity_mean"].temporalProperties().isActive()
    mins = {layers[n].renderer().classificationMin() for n in layers if n.startswith("velocity_")}
    maxs = {layers[n].renderer().classificationMax() for n in layers if n.startswith("velocity_")}
    assert len(mins) == 1 and len(maxs) == 1
    assert max(maxs) == pytest.approx(expected_velocity(2), rel=1e-4)
    qgis_core.QgsProject.instance().addMapLayers(list(layers.values()))  # removed at exit


def _check_rasters(res, folder):
    import rasterio

    assert res["N_MONTHS"] == 2
    paths = sorted(Path(p).name for p in res["RASTERS"])
    assert paths == ["velocity_2022-06.tif", "velocity_2022-07.tif", "velocity_mean.tif"]
    with rasterio.open(Path(folder) / "velocity_mean.tif") as ds:
        band = ds.read(1)
        assert ds.res == (4.0, 4.0) and ds.crs.to_epsg() == 2056
    assert np.nanmax(band) == pytest.approx(expected_velocity(2), rel=1e-5)
    assert np.nanmin(band) == pytest.approx(0.01 / 7.0, rel=1e-5)  # track 0: 1 cm/7 d down


@pytest.mark.parametrize("external", [False, True])
def test_export_rasters_in_qgis_or_external_python(
    plugin, run_outputs, tmp_path, monkeypatch, external
):
    if external:
        monkeypatch.setenv("TIMELAPSE_VELOCITY_PYTHON", sys.executable)
    res, _ = run_alg(
        "timelapsevelocity:exportrasters",
        {
            "VELOCITIES": str(run_outputs / "velocities.parquet"),
            "CRS": "EPSG:2056",
            "RESOLUTION": 4.0,
            "OUTPUT_FOLDER": str(tmp_path / "r"),
        },
    )
    _check_rasters(res, tmp_path / "r")


@pytest.mark.parametrize("external", [False, True])
def test_core_error_is_a_clean_processing_exception(plugin, tmp_path, monkeypatch, external):
    if external:
        monkeypatch.setenv("TIMELAPSE_VELOCITY_PYTHON", sys.executable)
    bad = tmp_path / "project.toml"
    bad.write_text('[project]\nname = "x"\nouput_dir = "out"\n')
    with pytest.raises(qgis_core.QgsProcessingException) as exc:
        run_alg("timelapsevelocity:runproject", {"PROJECT": str(bad)})
    msg = str(exc.value)
    assert "project.ouput_dir" in msg and "did you mean 'output_dir'" in msg
    assert "Traceback" not in msg


def test_progress_maps_to_feedback_and_cancel_stops():
    from timelapse_velocity_qgis.algorithms.base import FeedbackSink
    from timelapse_velocity_qgis.worker import CanceledError, StageProgress

    fb = qgis_core.QgsProcessingFeedback()
    bar = StageProgress(FeedbackSink(fb), 2, 4, desc="track", total=10)
    bar.update(5)
    assert fb.progress() == pytest.approx(100 * (2 + 0.5) / 4)
    fb.cancel()
    with pytest.raises(CanceledError):
        bar.update(1)
