"""Acceptance of issue 3 on the sample scene (sample_data/, truth in sample_data/truth/).

Registration of frame 0 (the reference frame, with snow patches the point cloud lacks) from
the approximate camera of project.toml and from further perturbed starts; back-projection
of moving-zone pixels against the ray-cast true surface; SIFT and LightGlue.
All slow (each registration renders and matches 3 times: ~10-25 s on a loaded 2-core box).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from timelapse_velocity.camera import Camera, rotation_angle_deg
from timelapse_velocity.errors import RegistrationError
from timelapse_velocity.registration import register_camera
from timelapse_velocity.registration_options import RegistrationOptions
from timelapse_velocity.sample.metrics import approximate_camera

SAMPLE = Path(os.environ.get("TLV_SAMPLE_DIR", Path(__file__).resolve().parents[1] / "sample_data"))
NEEDED = ["project.toml", "uav_2022.laz", "zones.gpkg", "truth/camera.json", "truth/scene.json"]
SIFT = RegistrationOptions(matcher="sift")

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sample():
    if not all((SAMPLE / p).is_file() for p in NEEDED):
        pytest.skip(f"sample scene not found under {SAMPLE} (make sample)")
    import geopandas as gpd
    from PIL import Image

    from timelapse_velocity.pointcloud import read_pointcloud

    truth = Camera.load_json(SAMPLE / "truth" / "camera.json")
    frame0 = sorted((SAMPLE / "images").glob("*.jpg"))[0]
    image = np.asarray(Image.open(frame0).convert("RGB"))
    approx = approximate_camera(SAMPLE)
    zones = gpd.read_file(SAMPLE / "zones.gpkg")
    moving = list(zones[zones["zone"] == "moving"].geometry)
    mask = np.ones(image.shape[:2], bool)
    mask[:20] = False  # burnt-in text banner
    return {
        "truth": truth,
        "image": image,
        "approx": approx,
        "moving": moving,
        "mask": mask,
        "cloud": read_pointcloud(SAMPLE / "uav_2022.laz"),
    }


def _errors(cam: Camera, truth: Camera):
    return (
        rotation_angle_deg(cam.R, truth.R),
        float(np.linalg.norm(cam.C - truth.C)),
        abs(cam.focal_px / truth.focal_px - 1),
    )


def _register_sample(sample):
    """The sample's first frame registered with SIFT from the project's approximate camera,
    the moving zone left out."""
    return register_camera(
        sample["image"],
        sample["cloud"],
        sample["approx"],
        SIFT,
        mask=sample["mask"],
        exclude_polygons=sample["moving"],
    )


@pytest.fixture(scope="module")
def registered(sample):
    t0 = time.perf_counter()
    res = _register_sample(sample)
    res.seconds = time.perf_counter() - t0
    return res


def test_sample_registration_from_project_approx(sample, registered):
    rot, centre, focal = _errors(registered.camera, sample["truth"])
    print(
        f"SIFT: rmse {registered.rmse_px:.3f} px, {registered.n_inliers} inliers of "
        f"{registered.n_matches} matches, rot {rot:.4f} deg, centre {centre:.3f} m, "
        f"focal {100 * focal:.3f} %, {registered.seconds:.1f} s"
    )
    assert registered.rmse_px <= 1.5
    assert rot <= 0.05  # deg
    assert focal <= 0.01
    assert centre <= 1.0  # m
    assert registered.distortion_fitted
    assert registered.iterations[-1]["dense_matches"] > 1000


def test_sample_registration_is_reproducible(sample, registered):
    again = _register_sample(sample)
    assert rotation_angle_deg(again.camera.R, registered.camera.R) < 1e-9
    assert np.allclose(again.camera.C, registered.camera.C, atol=1e-9, rtol=0)


# (d azimuth deg, d pitch deg, dE, dN, dH m, focal factor) on top of the truth
PERTURBED = [
    (5.0, 3.0, 15.0, -15.0, 5.0, 1.10),
    (-5.0, -3.0, -15.0, 15.0, -5.0, 0.90),
    (5.0, -3.0, -10.0, -10.0, 10.0, 0.92),
    (-4.0, 2.0, 15.0, 10.0, 0.0, 1.08),
]


@pytest.mark.parametrize("pert", PERTURBED, ids=lambda p: f"az{p[0]:+g}_pi{p[1]:+g}_f{p[5]:g}")
def test_sample_registration_from_far_start_converges_or_raises(sample, pert):
    truth = sample["truth"]
    az, pitch, roll = truth.angles
    da, dp, dE, dN, dH, ff = pert
    start = Camera.from_pose(
        truth.width,
        truth.height,
        truth.C + [dE, dN, dH],
        az + da,
        pitch + dp,
        0.0,
        focal_px=truth.focal_px * ff,
    )
    try:
        res = register_camera(
            sample["image"],
            sample["cloud"],
            start,
            SIFT,
            mask=sample["mask"],
            exclude_polygons=sample["moving"],
        )
    except RegistrationError as exc:
        assert "registration failed" in str(exc) and "try" in str(exc)
        print(f"{pert}: RegistrationError: {exc}")
        return
    rot, centre, focal = _errors(res.camera, truth)
    print(
        f"{pert}: rmse {res.rmse_px:.3f} rot {rot:.4f} deg centre {centre:.3f} m "
        f"focal {100 * focal:.3f} %"
    )
    assert rot <= 0.1 and centre <= 2.0 and focal <= 0.02


def test_sample_backprojection_moving_zone(sample, registered):
    """Median 3D error of back-projected moving-zone pixels <= 0.1 % of the range.

    Truth: the pixel's ray from the *true* camera cast on the true surface at the reference
    time (the generator's own tracer). The point cloud is 3 weeks older than frame 0, so its
    moving surface is slightly displaced: that is part of the measured error, as in reality.
    """
    import shapely

    from timelapse_velocity.georeference import backproject
    from timelapse_velocity.sample.scene import _tracer, _View, load_truth

    truth = load_truth(SAMPLE)
    cam, rendering = registered.camera, registered.rendering
    ys, xs = np.mgrid[20 : cam.height : 6, 0 : cam.width : 6]
    px = np.column_stack([xs.ravel(), ys.ravel()]).astype(float) + 0.37  # sub-pixel
    bp = backproject(cam, rendering, px, rmse_px=registered.rmse_px)
    ok = bp["valid"].to_numpy()
    moving = shapely.union_all(sample["moving"])
    inside = np.zeros(len(px), bool)
    inside[ok] = shapely.contains_xy(moving, bp["E"].to_numpy()[ok], bp["N"].to_numpy()[ok])
    assert inside.sum() > 500
    model = truth["model"]
    view = _View(model, _tracer(truth), truth["camera"], px[inside])
    hit = view.hit
    true_xyz = np.column_stack([view.x, view.y, view.z])[hit] + [model.E0, model.N0, 0.0]
    est = bp.loc[inside, ["E", "N", "H"]].to_numpy()[hit]
    err = np.linalg.norm(est - true_xyz, axis=1)
    rel = err / bp.loc[inside, "range_m"].to_numpy()[hit]
    print(
        f"back-projection, moving zone: n {hit.sum()}, median 3D error {np.median(err):.3f} m "
        f"({100 * np.median(rel):.4f} % of range), p90 {np.percentile(err, 90):.3f} m"
    )
    assert np.median(rel) <= 0.001


def test_sample_registration_lightglue(sample):
    from timelapse_velocity.weights import weight_path

    try:
        weight_path("disk"), weight_path("disk_lightglue")
    except Exception as exc:
        pytest.skip(f"LightGlue weights not prepared: {exc}")
    t0 = time.perf_counter()
    res = register_camera(
        sample["image"],
        sample["cloud"],
        sample["approx"],
        RegistrationOptions(matcher="lightglue"),
        mask=sample["mask"],
        exclude_polygons=sample["moving"],
    )
    rot, centre, focal = _errors(res.camera, sample["truth"])
    print(
        f"LightGlue: rmse {res.rmse_px:.3f} px, {res.n_inliers} inliers of {res.n_matches} "
        f"matches, rot {rot:.4f} deg, centre {centre:.3f} m, focal {100 * focal:.3f} %, "
        f"{time.perf_counter() - t0:.1f} s"
    )
    assert res.rmse_px <= 1.5 and rot <= 0.05 and focal <= 0.01 and centre <= 1.0
