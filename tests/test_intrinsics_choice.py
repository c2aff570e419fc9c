"""The intrinsics chosen by held-out error (intrinsics_choice.py): matches in two bands at
the bottom corners (snow above, moving ground between) of a camera whose principal point is
off-centre and whose lens has radial distortion. Holding both (the coverage rule) leaves a
camera that fits its matches yet misses the ground between them by pixels; the choice must
find the free model, and must not free parameters that a distortion-free, centred camera
does not need."""

from __future__ import annotations

import numpy as np
import pytest
from resection_scenes import banded_scene

from timelapse_velocity.camera import Camera
from timelapse_velocity.camera_fit import coverage_ok
from timelapse_velocity.intrinsics_choice import ChoiceSettings, choose_intrinsics
from timelapse_velocity.resection import resect

W, H = 1024, 768  # banded_scene's image size


def _held_camera(truth: Camera, px, xyz, seed: int):
    """What the coverage rule gives: principal point at the centre, no distortion."""
    rng = np.random.default_rng(seed + 7)
    approx = Camera.from_pose(
        W,
        H,
        truth.C + rng.uniform(-5, 5, 3),
        truth.angles[0] + rng.uniform(-1, 1),
        truth.angles[1] + rng.uniform(-1, 1),
        truth.angles[2],
        truth.focal_px * rng.uniform(0.95, 1.05),
    )
    res = resect(px, xyz, approx, distortion="auto", seed=seed)
    return approx, res


def _ground_error(cam: Camera, g_px, g_xyz) -> tuple[float, float]:
    d = np.linalg.norm(cam.project(g_xyz)[0] - g_px, axis=1)
    return float(np.median(d)), float(np.percentile(d, 90))


def _settings(approx: Camera) -> ChoiceSettings:
    return ChoiceSettings(prior_pp=(approx.K[0, 2], approx.K[1, 2]), max_pp_shift_px=0.02 * W)


@pytest.mark.parametrize("seed", range(6))
def test_banded_matches_choose_free_principal_point_and_distortion(seed):
    truth, px, xyz, g_px, g_xyz = banded_scene(100 + seed)
    approx, res = _held_camera(truth, px, xyz, seed)
    # the coverage rule holds both: the precondition of this test
    assert not coverage_ok(px, res.inliers, W, H)
    held_med, held_p90 = _ground_error(res.camera, g_px, g_xyz)
    choice = choose_intrinsics(res.camera, px, xyz, res.inliers, _settings(approx))
    med, p90 = _ground_error(choice.camera, g_px, g_xyz)
    assert choice.name == "k1k2+pp", choice.scores
    # truth: the ground between and above the bands within 0.5 px (median) / 1.5 px (p90)
    assert med <= 0.5 and p90 <= 1.5, (med, p90, held_med, held_p90)
    assert p90 < 0.5 * held_p90  # and clearly better than holding them
    assert np.max(np.abs(choice.camera.K[:2, 2] - truth.K[:2, 2])) < 8.0  # px


@pytest.mark.parametrize("seed", range(4))
def test_centred_distortion_free_camera_keeps_the_simple_model(seed):
    truth, px, xyz, g_px, g_xyz = banded_scene(200 + seed, dist=(0.0, 0.0), pp_offset=(0, 0))
    approx, res = _held_camera(truth, px, xyz, seed)
    choice = choose_intrinsics(res.camera, px, xyz, res.inliers, _settings(approx))
    assert choice.name == "none", choice.scores
    med, p90 = _ground_error(choice.camera, g_px, g_xyz)
    assert med <= 0.3 and p90 <= 1.0, (med, p90)
