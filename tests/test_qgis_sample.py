"""The plugin's pipeline algorithms on the bundled sample scene, in a real QGIS: run the
project through ``processing.run`` (once per session, on a copy), resume, load the results,
validate against the survey as a QGIS layer. Skipped without QGIS or without sample_data/.
"""

from __future__ import annotations

import json
import shutil

import pandas as pd
import pytest
from test_qgis_plugin import qgis_core, run_alg  # noqa: F401

pytestmark = [pytest.mark.qgis, pytest.mark.slow]


@pytest.fixture(scope="session")
def sample_run(plugin, sample_dir, tmp_path_factory):  # noqa: F811
    """A copy of sample_data/ run to the end through timelapsevelocity:runproject."""
    if not any((sample_dir / "images").glob("*.jpg")):
        pytest.skip("sample_data/images is empty; regenerate the sample scene")
    root = tmp_path_factory.mktemp("sample") / "scene"
    shutil.copytree(sample_dir, root, ignore=shutil.ignore_patterns("out"))
    fb = qgis_core.QgsProcessingFeedback()
    progress = []
    fb.progressChanged.connect(progress.append)
    res, _ = run_alg(
        "timelapsevelocity:runproject", {"PROJECT": str(root / "project.toml")}, feedback=fb
    )
    return root, res, progress


def test_run_project_writes_the_outputs(sample_run):
    root, res, progress = sample_run
    from timelapse_velocity.config import load_project
    from timelapse_velocity.pipeline import run_summary

    out = root / "out"
    assert res["OUTPUT_DIR"] == str(out) and res["GPKG"] == str(out / "velocities.gpkg")
    for name in ("velocities.gpkg", "validation.csv", "camera.json"):
        assert (out / name).is_file(), name
    assert sorted(p.name for p in (out / "rasters").glob("velocity_2022-*.tif"))
    summary = json.loads(res["SUMMARY"])
    assert summary == json.loads(
        json.dumps(run_summary(load_project(root / "project.toml")), default=str)
    )
    assert progress and max(progress) == pytest.approx(100.0)
    assert progress == sorted(progress)  # monotonic over the stages
    truth = json.loads((root / "truth" / "scene.json").read_text())
    med = summary["kinematics"]["median_moving_v3d_m_per_day"]
    # whole-chain smoke check; the accuracy itself is tested with the core
    assert med == pytest.approx(truth["true_median_velocity_m_per_day"], rel=0.35)


def test_second_run_is_up_to_date(sample_run):
    root, _, _ = sample_run
    res, _ = run_alg("timelapsevelocity:computevelocities", {"PROJECT": str(root / "project.toml")})
    assert res["VELOCITIES"] == str(root / "out" / "work" / "velocities.parquet")
    assert res["MEDIAN_MOVING_V3D"] == pytest.approx(
        json.loads(res["SUMMARY"])["kinematics"]["median_moving_v3d_m_per_day"]
    )


def test_load_results_of_the_sample(sample_run):
    root, _, _ = sample_run
    res, _ = run_alg("timelapsevelocity:loadresults", {"PROJECT": str(root / "project.toml")})
    layers = {lyr.name(): lyr for lyr in res["LAYERS"]}
    v = layers["velocities"]
    assert isinstance(v.renderer(), qgis_core.QgsGraduatedSymbolRenderer)
    assert v.renderer().classAttribute() == "v3d_m_per_day"
    assert v.temporalProperties().isActive()
    assert v.featureCount() == len(pd.read_parquet(root / "out" / "work" / "velocities.parquet"))
    qgis_core.QgsProject.instance().addMapLayers(list(layers.values()))


def test_validate_against_a_survey_layer(sample_run):
    """survey.csv (LV03, total station) as a QGIS layer gives the same per-point comparison
    as the project's own [validation] run (same survey rows, same tracking)."""
    root, _, _ = sample_run
    before = pd.read_csv(root / "out" / "validation.csv")
    uri = (
        f"file://{root / 'survey.csv'}?type=csv&delimiter=,&xField=E&yField=N"
        "&crs=EPSG:21781&detectTypes=yes&geomType=point"
    )
    layer = qgis_core.QgsVectorLayer(uri, "survey", "delimitedtext")
    assert layer.isValid() and layer.featureCount() > 0
    res, _ = run_alg(
        "timelapsevelocity:validatesurvey",
        {
            "PROJECT": str(root / "project.toml"),
            "INPUT": layer,
            "POINT_ID_FIELD": "point_id",
            "TIME_FIELD": "time",
            "HEIGHT_FIELD": "H",
            "SOURCE_FIELD": "source",
        },
    )
    after = pd.read_csv(res["VALIDATION_CSV"])
    ts_ids = set(pd.read_csv(root / "survey.csv")["point_id"].astype(str))
    assert res["N_POINTS"] == len(set(after["point_id"]) - {"MAE"}) > 0
    assert set(after["point_id"]) - {"MAE"} <= ts_ids
    merged = before.merge(after, on="point_id", suffixes=("_cli", "_qgis"))
    merged = merged[merged["point_id"].isin(ts_ids)]
    assert len(merged) == res["N_POINTS"]
    # the track stage reruns with another query set (the GNSS point left out). KLT accepts a
    # step by its neighbours' median step, so a patch next to the removed one moves by up to
    # ~0.1 px (~3 cm at 250 m, f = 800 px); every frame's global shift (the median residual
    # of the confirmed points) changes a little, and LK stops at 0.03 px steps, so the
    # other points move by ~0.01 px (~1-3 mm): 5 mm typically (measured median 1.4 mm),
    # 5 cm at most (measured 3.4 cm), well below the expected 3D error (sigma ~ 0.2 m).
    # A point the run follows badly anyway (its image line 1.5 m off the survey's: TS05,
    # tracked through 4 of 7 epochs) can settle elsewhere: measured 0.20 m, 13 % of its own
    # difference; such points are held to a fifth of their difference.
    d = (merged["diff_total_m_qgis"] - merged["diff_total_m_cli"]).abs()
    good = merged["diff_total_m_cli"] < 0.5
    assert d.median() < 5e-3 and d[good].max() < 5e-2
    assert (d[~good] < 0.2 * merged.loc[~good, "diff_total_m_cli"]).all()
    assert res["MAE_M"] == pytest.approx(
        after.loc[after["point_id"] == "MAE", "diff_total_m"].iloc[0]
    )
    del layer
