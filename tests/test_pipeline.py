"""The whole pipeline on the bundled sample scene: outputs, accuracy against truth, resume."""

from __future__ import annotations

import shutil
import sqlite3

import numpy as np
import pandas as pd
import pytest
from output_contract import VALIDATION_FIELDS, VELOCITY_FIELDS  # tests/ is on sys.path

from timelapse_velocity.config import load_project
from timelapse_velocity.errors import LockError
from timelapse_velocity.pipeline import STAGES, run, run_lock

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sample_run(sample_dir, tmp_path_factory):
    """A copy of the sample scene, run once through every stage."""
    d = tmp_path_factory.mktemp("sample") / "scene"
    shutil.copytree(sample_dir, d, ignore=shutil.ignore_patterns("out"))
    project = load_project(d / "project.toml")
    results = run(project)
    assert [r.name for r in results] == list(STAGES) and all(r.ran for r in results)
    return d, project


def test_outputs_follow_the_contract(sample_run):
    import pyogrio
    import rasterio

    d, project = sample_run
    out = project.output_dir
    gp = out / "velocities.gpkg"
    layers = {name for name, _ in pyogrio.list_layers(gp)}
    assert {"velocities", "tracks", "lod", "validation"} <= layers
    info = pyogrio.read_info(gp, layer="velocities")
    assert set(VELOCITY_FIELDS) <= set(info["fields"])
    assert info["geometry_type"] == "Point Z" and info["features"] > 100
    assert "2056" in info["crs"]
    assert "LineString" in pyogrio.read_info(gp, layer="tracks")["geometry_type"]
    val = pd.read_csv(out / "validation.csv")
    assert list(val.columns[: len(VALIDATION_FIELDS)]) == VALIDATION_FIELDS
    rasters = sorted((out / "rasters").glob("velocity_20??-??.tif"))
    assert len(rasters) >= 3
    with rasterio.open(rasters[0]) as ds:
        assert ds.crs.to_epsg() == 2056 and ds.dtypes[0] == "float32"
        assert np.isnan(ds.nodata)
    import json

    cam = json.loads((out / "camera.json").read_text())
    for key in ("width", "height", "K", "dist", "R", "C", "rmse_px", "n_inliers", "approximate"):
        assert key in cam
    con = sqlite3.connect(gp)
    try:
        (n,) = con.execute("select count(*) from gpkg_contents").fetchone()
    finally:
        con.close()
    assert n >= 4


def test_median_moving_velocity_within_25_percent_of_truth(sample_run):
    from timelapse_velocity.sample.demo import compare_with_truth

    d, project = sample_run
    c = compare_with_truth(d, project.output_dir)
    assert c["n_moving_velocities"] > 100
    assert abs(c["median_error_pct"]) <= 25.0, c


def test_stabilisation_masks_the_moving_zone(sample_run):
    """The homographies rest on the usable area without the moving zone: no reference pixel
    whose rendered ground lies in the moving polygon is in work/stabilize_mask.png; stable
    ground away from it is."""
    import json

    import cv2

    from timelapse_velocity.render import Rendering
    from timelapse_velocity.zones import assign_zones, read_zones

    d, project = sample_run
    work = project.work_dir
    stab = cv2.imread(str(work / "stabilize_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    usable = cv2.imread(str(work / "mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    r = Rendering.load_npz(work / "reference_render.npz")
    zones = read_zones(d / "zones.gpkg", project_crs="EPSG:2056")
    iy, ix = np.nonzero(r.valid & usable)
    label = assign_zones(r.xyz[iy, ix, 0], r.xyz[iy, ix, 1], zones)
    assert (label == "moving").sum() > 1000
    assert not stab[iy, ix][label == "moving"].any()
    assert not (stab & ~usable).any()
    # stable ground farther than the dilation (1 % of the width) from the moving zone: kept
    moving = np.zeros_like(usable)
    moving[iy[label == "moving"], ix[label == "moving"]] = True
    far = (
        cv2.distanceTransform((~moving).astype(np.uint8), cv2.DIST_L2, 5) > 0.02 * r.valid.shape[1]
    )
    stable = label == "stable"
    assert stab[iy, ix][stable & far[iy, ix]].mean() > 0.99
    summary = json.loads((work / "state" / "stabilize.json").read_text())["summary"]
    assert 0.02 < summary["moving_masked_fraction"] < 0.9


def test_library_tracking_of_the_first_batch_matches_the_track_stage(sample_run):
    """track_sequence on the first batch's 11 images, with the stage's masks, queries (the
    grid, then the extra stable-zone queries, in the stage's order) and survey-point
    positions, gives the stage's tracks.parquet rows: positions to 1e-6 px, flags and
    validity equal."""
    import cv2

    from timelapse_velocity import SequenceOptions, track_sequence

    d, project = sample_run
    work = project.work_dir
    frames = pd.read_parquet(work / "frames.parquet")
    frames = frames[frames["frame"] >= 0].sort_values("frame")
    stage = pd.read_parquet(work / "tracks.parquet")
    b0 = stage[stage["batch"] == 0]
    first = b0[b0["frame"] == b0["frame"].min()].sort_values("point_index")
    grid, extra = first[first["kind"] == "grid"], first[first["kind"] == "stable"]
    survey = first[first["kind"] == "survey"]
    queries = pd.concat([grid, extra])
    assert np.isfinite(queries[["x", "y"]].to_numpy()).all() and len(survey) >= 5
    usable = cv2.imread(str(work / "mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    stab = cv2.imread(str(work / "stabilize_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    n = b0["frame"].nunique()
    lib = track_sequence(
        frames["path"].tolist()[:n],
        times=frames["time"].tolist()[:n],
        queries=queries[["x", "y"]].to_numpy(),
        points=survey[["name", "x", "y"]],
        mask=usable,
        exclude=~stab,
        stable=(queries["image_zone"] == "stable").to_numpy(),
        options=SequenceOptions.from_tracking(project.tracking),
    ).tracks
    assert lib["batch"].unique().tolist() == [0]
    got = lib[lib["kind"] == "grid"]
    n_grid = len(grid)
    pairs = [
        ("grid", got[got["point_index"] < n_grid]),
        ("stable", got[got["point_index"] >= n_grid]),
        ("survey", lib[lib["kind"] == "named"]),
    ]
    for kind, b in pairs:
        a = b0[b0["kind"] == kind].sort_values(["frame", "point_index"])
        b = b.sort_values(["frame", "point_index"])
        assert len(a) == len(b) > 0, kind
        for c in ("x", "y", "x_raw", "y_raw", "shift_x", "shift_y"):
            np.testing.assert_allclose(
                b[c].to_numpy(),
                a[c].to_numpy(),
                rtol=0,
                atol=1e-6,
                equal_nan=True,
                err_msg=f"{kind} {c}",
            )
            print(
                kind,
                c,
                "max |library - stage| px",
                np.nanmax(np.abs(b[c].to_numpy() - a[c].to_numpy())),
            )
        for c in ("flags", "valid", "time") + (("name",) if kind == "survey" else ()):
            assert (b[c].to_numpy() == a[c].to_numpy()).all(), (kind, c)


def test_second_run_does_no_work(sample_run):
    d, project = sample_run
    results = run(project)
    assert not any(r.ran for r in results)


def test_deleting_an_artifact_reruns_that_stage_and_the_later_ones(sample_run):
    d, project = sample_run
    (project.work_dir / "tracks3d.parquet").unlink()
    results = run(project)
    ran = [r.name for r in results if r.ran]
    assert ran == list(STAGES[STAGES.index("georeference") :])
    # and a second pass is quiet again
    assert not any(r.ran for r in run(project))


def test_a_second_run_on_the_same_folder_is_refused(sample_run):
    d, project = sample_run
    with run_lock(project.work_dir):
        with pytest.raises(LockError, match="another run"):
            run(project)
