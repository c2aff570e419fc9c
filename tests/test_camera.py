"""Camera model: angles <-> R, project <-> rays, OpenCV agreement, JSON round trip."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from strategies import angles, lens  # tests/ is on sys.path

from timelapse_velocity.camera import (
    Camera,
    angles_from_rotation,
    rotation_angle_deg,
    rotation_from_angles,
)


@settings(max_examples=300, deadline=None)
@given(angles)
def test_angles_round_trip(a):
    az, pitch, roll = a
    R = rotation_from_angles(az, pitch, roll)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1)
    az2, p2, r2 = angles_from_rotation(R)
    assert rotation_angle_deg(R, rotation_from_angles(az2, p2, r2)) < 1e-6
    assert p2 == pytest.approx(pitch, abs=1e-6) and r2 == pytest.approx(roll, abs=1e-6)
    assert (az2 - az + 180) % 360 - 180 == pytest.approx(0, abs=1e-6)


def test_conventions():
    # azimuth 90 looks east: a point east of the camera projects to the principal point
    cam = Camera.from_pose(1000, 800, [0, 0, 0], 90, 0, 0, focal_px=1000, cx=500, cy=400)
    px, depth = cam.project(np.array([[100.0, 0, 0]]))
    assert np.allclose(px, [[500, 400]]) and depth[0] == pytest.approx(100)
    # a point north of it (to the left when looking east) has x < cx; a higher one has y < cy
    px, _ = cam.project(np.array([[100.0, 10, 0], [100.0, 0, 10]]))
    assert px[0, 0] < 500 and px[1, 1] < 400
    # negative pitch looks down: a point below the horizon projects to the image centre
    cam = Camera.from_pose(1000, 800, [0, 0, 0], 0, -30, 0, focal_px=1000, cx=500, cy=400)
    px, _ = cam.project(np.array([[0.0, np.cos(np.radians(30)), -0.5]]))
    assert np.allclose(px, [[500, 400]], atol=1e-9)
    # positive roll = clockwise seen from behind: a point right of centre moves down
    cam = Camera.from_pose(1000, 800, [0, 0, 0], 0, 0, 10, focal_px=1000, cx=500, cy=400)
    px, _ = cam.project(np.array([[10.0, 100, 0]]))
    assert px[0, 1] < 400  # the scene appears rotated anticlockwise in the image


@settings(max_examples=200, deadline=None)
@given(angles, st.floats(600, 3000), lens(k1=(-0.12, 0.1), k2=(0.0, 0.03)))
def test_project_rays_round_trip_matches_opencv(a, f, dist):
    """Lenses whose distortion stays invertible over the image (k2 >= 0, |k1| moderate)."""
    cam = Camera.from_pose(1024, 768, [2628620.0, 1104520.0, 2800.0], *a, focal_px=f, dist=dist)
    rng = np.random.default_rng(0)
    px = rng.uniform([0, 0], [1023, 767], (50, 2))
    rays = cam.rays(px)
    xyz = cam.C + rays * rng.uniform(50, 500, (50, 1))
    back, depth = cam.project(xyz)
    assert np.all(depth > 0)
    assert np.abs(back - px).max() < 1e-3
    rv, tv = cam.rvec_tvec
    ocv, _ = cv2.projectPoints(xyz - cam.C, rv, np.zeros(3), cam.K, cam.dist)
    assert np.abs(ocv.reshape(-1, 2) - back).max() < 1e-6


def test_behind_camera_is_nan():
    cam = Camera.from_pose(100, 100, [0, 0, 0], 0, 0, 0, focal_px=100)
    px, depth = cam.project(np.array([[0.0, -10, 0]]))
    assert np.isnan(px).all() and depth[0] < 0


def test_json_round_trip(tmp_path):
    cam = Camera.from_pose(
        2048,
        1536,
        [2628621.7, 1104518.2, 2799.2],
        70,
        12,
        -1,
        focal_px=1300,
        cx=1024.5,
        cy=769.2,
        dist=[-0.05, 0.01, 0, 0, 0],
    )
    cam.save_json(tmp_path / "camera.json", rmse_px=0.8, n_inliers=321)
    back = Camera.load_json(tmp_path / "camera.json")
    assert np.array_equal(back.R, cam.R) and np.array_equal(back.C, cam.C)
    assert np.array_equal(back.K, cam.K) and np.array_equal(back.dist, cam.dist)
    import json

    d = json.loads((tmp_path / "camera.json").read_text())
    assert d["rmse_px"] == 0.8 and d["n_inliers"] == 321 and d["width"] == 2048


def test_strong_barrel_distortion_does_not_fold_outside_points_into_the_image():
    """k1 -0.053, k2 -0.016 at f 906 px on 2048x1536: r_distorted peaks at r = 1.645
    (slope 1 + 3 k1 r^2 + 5 k2 r^4 = 0) and the image corners lie beyond what the model
    reaches; points farther off-axis than the fold (e.g. the ground beside and below the
    camera) must not project into the image."""
    cam = Camera.from_pose(2048, 1536, [0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 906.0)
    cam.dist[:2] = (-0.0528, -0.0156)
    k1, k2 = cam.dist[:2]
    r = cam.fold_radius()
    assert 1 + 3 * k1 * r**2 + 5 * k2 * r**4 == pytest.approx(0.0, abs=2e-3)
    assert r == pytest.approx(1.645, abs=0.002)
    # normalised radius 2.5 (68 deg off-axis) would fold to r_d = 2.5 (1 + k1 6.25 + k2 39)
    # = 0.15 -> 136 px from the centre, inside the image
    d = np.array([[2.5, 0.0, 1.0], [0.0, 2.0, 1.0], [1.0, 0.5, 1.0]])
    pc = d @ cam.R  # camera frame -> world (C = 0)
    px, depth = cam.project(pc * 100.0)
    assert np.all(depth > 0)
    assert np.isnan(px[:2]).all()  # beyond the fold: not imaged
    assert np.isfinite(px[2]).all() and cam.in_image(px[2:]).all()  # r 1.12: imaged
    plain = Camera.from_pose(2048, 1536, [0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 906.0)
    assert plain.fold_radius() == float("inf")
