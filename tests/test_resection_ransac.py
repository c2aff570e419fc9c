"""Resection with many outliers: the P4Pf LO-RANSAC (resection_ransac.py) and resect() on it."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from conftest import REAL  # tests/ is on sys.path
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from resection_scenes import approximate_camera, outlier_scene

from timelapse_velocity.camera import Camera, rotation_angle_deg
from timelapse_velocity.errors import InputError, RegistrationError
from timelapse_velocity.resection import resect
from timelapse_velocity.resection_ransac import (
    RansacOptions,
    _p3p,
    _p4pf,
    draws_needed,
    ransac_camera,
)

pytest.importorskip("cv2")

WCAM04_CENTRE = np.array([2628621.7, 1104518.2, 2799.2])  # LV95 m, fitted to all 840 pairs
WCAM04_FOCAL_PX = 1300.0


def _true_inlier_errors(scene, cam):
    """(K,) px: the true inliers' 3D points projected by ``cam`` vs by the true camera."""
    X = scene.xyz[scene.inlier]
    return np.linalg.norm(cam.project(X)[0] - scene.camera.project(X)[0], axis=1)


# ---- stopping rule and minimal solvers ----------------------------------------------------
def test_draws_needed_follows_the_formula_and_never_divides_by_zero():
    # log(0.001) / log(1 - 0.2**4) = 4313.9
    assert draws_needed(0.2, 0.999) == 4314
    assert draws_needed(0.2, 0.999, eta=0.5) == math.ceil(math.log(1e-3) / math.log1p(-0.0008))
    assert draws_needed(1.0, 0.999) == 1  # w clamped below 1
    assert draws_needed(0.0, 0.999) == 2**62  # w clamped above 0: huge, not an error
    assert draws_needed(1e-3, 0.999) == math.ceil(math.log(1e-3) / math.log1p(-1e-12))
    ks = [draws_needed(w, 0.999) for w in (0.9, 0.5, 0.3, 0.2, 0.1)]
    assert ks == sorted(ks)


def _random_view(seed, n=60):
    rng = np.random.default_rng(seed)
    cam = Camera.from_pose(
        2048,
        1536,
        [10.0, -20.0, 30.0],
        rng.uniform(0, 360),
        rng.uniform(-30, 0),
        rng.uniform(-5, 5),
        rng.uniform(700, 2800),
    )
    uv = np.column_stack([rng.uniform(0, 2047, n), rng.uniform(0, 1535, n)])
    X = cam.C + cam.rays(uv) * rng.uniform(80, 1500, n)[:, None]
    return cam, uv, X


def test_p3p_recovers_exact_pose():
    cam, uv, X = _random_view(3)
    idx = np.random.default_rng(0).choice(len(uv), (40, 3))
    idx = idx[np.all(np.diff(np.sort(idx, axis=1), axis=1) > 0, axis=1)]
    rays = cam.rays(uv[idx].reshape(-1, 2)) @ cam.R.T  # camera-frame unit rays
    R, t, valid = _p3p(rays.reshape(-1, 3, 3), X[idx])
    t_true = -cam.R @ cam.C
    err = np.where(
        valid, np.abs(R - cam.R).max(axis=(2, 3)) + np.abs(t - t_true).max(axis=2) / 1e3, np.inf
    ).min(axis=1)
    assert np.all(err < 1e-8)  # one branch is the true pose for every triple


def test_p4pf_recovers_focal_length_from_four_exact_pairs():
    cam, uv, X = _random_view(4)
    idx = np.random.default_rng(1).choice(len(uv), (40, 4))
    uvc = uv - cam.K[:2, 2]
    R, t, f, ok = _p4pf(uvc[idx], X[idx], 2048 * np.geomspace(0.2, 5, 24))
    assert ok.mean() > 0.9
    assert np.median(np.abs(f[ok] / cam.focal_px - 1)) < 0.005
    assert np.median([rotation_angle_deg(r, cam.R) for r in R[ok]]) < 0.05


# ---- 80 % outliers ----------------------------------------------------------------------------
def _check_80_percent(seed, with_approx):
    scene = outlier_scene(seed)  # 1500 pairs, 20 % true with 0.3-0.5 px noise
    approx = approximate_camera(scene.camera, seed) if with_approx else None
    res = resect(
        scene.px, scene.xyz, approx, width=scene.camera.width, height=scene.camera.height, seed=seed
    )
    e = _true_inlier_errors(scene, res.camera)
    assert np.sqrt(np.mean(e**2)) <= 0.5, seed  # RMS vs the noise-free projections
    assert np.mean(res.inliers[scene.inlier]) >= 0.97, seed  # recall of the true inliers
    assert np.mean(scene.inlier[res.inliers]) >= 0.97, seed  # precision
    assert abs(res.camera.focal_px / scene.camera.focal_px - 1) < 0.01, seed


@pytest.mark.parametrize("with_approx", [False, True])
def test_resect_with_80_percent_outliers_one_seed(with_approx):
    _check_80_percent(7, with_approx)


def test_resect_with_80_percent_outliers_and_principal_point_off_centre():
    """The search holds the principal point at the centre; it is 2 % of the width off."""
    scene = outlier_scene(8, pp_offset_rel=0.02)
    res = resect(
        scene.px, scene.xyz, None, width=scene.camera.width, height=scene.camera.height, seed=8
    )
    e = _true_inlier_errors(scene, res.camera)
    assert np.sqrt(np.mean(e**2)) <= 0.5
    assert np.mean(res.inliers[scene.inlier]) >= 0.97


@pytest.mark.slow
@pytest.mark.parametrize("with_approx", [False, True])
def test_resect_with_80_percent_outliers_ten_seeds(with_approx):
    """Acceptance: 10 scenes (seeds not used while developing), all within 0.5 px."""
    for seed in range(300, 310):
        _check_80_percent(seed, with_approx)


def test_ransac_is_deterministic_and_seed_independent():
    scene = outlier_scene(11, n=400, inlier_ratio=0.3)
    o = np.median(scene.xyz, axis=0)
    args = (scene.px, scene.xyz - o, scene.camera.width, scene.camera.height, 4.0)
    a = ransac_camera(*args, origin=o, seed=5)
    b = ransac_camera(*args, origin=o, seed=5)
    assert np.array_equal(a.camera.R, b.camera.R) and np.array_equal(a.camera.C, b.camera.C)
    assert a.stopped_by == "confidence" and a.draws >= a.needed
    c = ransac_camera(*args, origin=o, seed=6)
    assert np.array_equal(a.inliers, c.inliers)  # the same model through LO
    assert np.linalg.norm(a.camera.C - c.camera.C) < 0.01


def test_resect_warns_when_few_pairs_are_inliers(caplog):
    scene = outlier_scene(12, n=400, inlier_ratio=0.25)
    with caplog.at_level(logging.WARNING, logger="timelapse_velocity.registration"):
        resect(scene.px, scene.xyz, None, width=scene.camera.width, height=scene.camera.height)
    assert any(
        "fit the camera" in r.getMessage() and "< 30 %" in r.getMessage() for r in caplog.records
    )
    caplog.clear()
    keep = scene.inlier | (np.cumsum(~scene.inlier) <= 20)  # ~85 % inliers
    with caplog.at_level(logging.WARNING, logger="timelapse_velocity.registration"):
        resect(
            scene.px[keep],
            scene.xyz[keep],
            None,
            width=scene.camera.width,
            height=scene.camera.height,
        )
    assert not [r for r in caplog.records if "fit the camera" in r.getMessage()]


# ---- any input: a camera or one of two errors with a message ---------------------------------
FAST = RansacOptions(max_draws=3000, time_budget_s=10.0)


def _pairs(kind, n, rng):
    cam, uv, X = _random_view(int(rng.integers(0, 1000)), max(n, 1))
    uv, X = uv[:n].copy(), X[:n].copy()
    if kind == "nan" and n:
        uv[rng.random(n) < 0.3, 0] = np.nan
        X[rng.random(n) < 0.3, 2] = np.inf
    elif kind == "duplicates" and n:
        uv[:] = uv[0]
        X[:] = X[0]
    elif kind == "collinear":
        s = rng.uniform(0, 1, n)[:, None]
        uv = np.array([100.0, 200.0]) + s * [1500.0, 900.0]
        X = cam.C + s * [100.0, 400.0, -50.0] + [0, 300.0, 0]
    elif kind == "coplanar" and n:  # a plane seen by the camera: pairs are consistent
        X[:, 2] = X[:, 2].mean()
        uv = cam.project(X)[0]
    elif kind == "huge":
        uv *= 1e200
        X *= 1e300
    elif kind == "outliers":
        uv = rng.uniform(0, 2047, (n, 2))
        X = rng.uniform(-1e3, 1e3, (n, 3))
    return cam, uv, X


KINDS = ["clean", "nan", "duplicates", "collinear", "coplanar", "huge", "outliers"]


def _resect_or_clear_error(uv, X, approx):
    try:
        res = resect(uv, X, approx, width=2048, height=1536, ransac=FAST, min_inliers=6)
    except (InputError, RegistrationError) as exc:
        assert str(exc).strip()
        return None
    assert res.n_inliers >= 6 and np.isfinite(res.rmse_px)
    assert np.all(np.isfinite(res.camera.K)) and np.all(np.isfinite(res.camera.C))
    return res


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(KINDS), st.integers(0, 10), st.booleans(), st.integers(0, 2**31 - 1))
def test_resect_any_small_input_gives_a_camera_or_a_clear_error(kind, n, with_approx, seed):
    rng = np.random.default_rng(seed)
    cam, uv, X = _pairs(kind, n, rng)
    _resect_or_clear_error(uv, X, cam.copy() if with_approx else None)


finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.integers(0, 12).flatmap(
        lambda n: st.tuples(
            arrays(np.float64, (n, 2), elements=finite_or_not),
            arrays(np.float64, (n, 3), elements=finite_or_not),
        )
    ),
    st.booleans(),
)
def test_resect_arbitrary_floats_give_a_camera_or_a_clear_error(pairs, with_approx):
    uv, X = pairs
    approx = None
    if with_approx:
        approx = Camera.from_pose(2048, 1536, [0.0, 0.0, 0.0], 0.0, -10.0, 0.0, 1500.0)
    _resect_or_clear_error(uv, X, approx)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("with_approx", [False, True])
def test_resect_larger_degenerate_inputs_give_a_camera_or_a_clear_error(kind, with_approx):
    rng = np.random.default_rng(KINDS.index(kind))
    cam, uv, X = _pairs(kind, 80, rng)
    res = _resect_or_clear_error(uv, X, cam.copy() if with_approx else None)
    if kind in ("clean", "coplanar"):  # consistent pairs: the true camera
        assert res is not None and np.linalg.norm(res.camera.C - cam.C) < 0.5
    if kind in ("duplicates", "collinear", "huge"):
        assert res is None


def test_resect_malformed_arrays_raise_input_error():
    with pytest.raises(InputError, match="numbers"):
        resect(np.zeros(5), np.zeros((2, 3)), None, width=100, height=100)
    with pytest.raises(InputError, match="as many"):
        resect(np.zeros((3, 2)), np.zeros((2, 3)), None, width=100, height=100)
    with pytest.raises(InputError, match="positive image size"):
        resect(np.zeros((8, 2)), np.zeros((8, 3)), None, width=0, height=100)


# ---- real camera: Grabengufer Wcam04 -----------------------------------------------------------
def wcam04_pairs_mostly_wrong():
    """2D-3D pairs of Wcam04 of which ~18 % fit one camera: the 45x45 query grid of frame 1
    (the ~840 points the authors referenced with their XYZ, the rest -- sky, foreground, far
    valley -- with the XYZ of the nearest referenced grid point), plus a second grid half a
    step off, each pixel with the XYZ of one of its two nearest referenced grid points
    (nearest-point coordinates ~20-60 px away)."""
    from scipy.spatial import cKDTree

    grid_file = REAL / "authors_pips_tracks" / "m220606170502705_raw_points1.txt"
    pts_file = REAL / "authors_3d" / "tracked_coordinates_1.txt"
    if not (grid_file.is_file() and pts_file.is_file()):
        pytest.skip(f"real Grabengufer data not found under {REAL} (set TLV_REAL_DATA)")
    grid = np.loadtxt(grid_file)
    tab = np.loadtxt(pts_file, skiprows=1)
    ids = tab[:, 0].astype(int)
    xyz = np.full((len(grid), 3), np.nan)
    xyz[ids] = tab[:, 1:4]
    have = np.isfinite(xyz[:, 0])
    tree = cKDTree(grid[have])
    xyz[~have] = xyz[have][tree.query(grid[~have])[1]]
    extra = grid + [23.1, 17.3]
    extra = extra[(extra[:, 0] < 2047) & (extra[:, 1] < 1535)]
    two = tree.query(extra, k=2)[1]
    pick = two[np.arange(len(two)), np.random.default_rng(0).integers(0, 2, len(two))]
    return np.vstack([grid, extra]), np.vstack([xyz, xyz[have][pick]])


@pytest.mark.real
@pytest.mark.slow
def test_resect_real_wcam04_without_approximate_camera_five_seeds():
    px, xyz = wcam04_pairs_mostly_wrong()
    centres = []
    for seed in range(5):
        res = resect(px, xyz, None, width=2048, height=1536, ransac_px=2.0, seed=seed)
        assert np.linalg.norm(res.camera.C - WCAM04_CENTRE) < 2.0
        assert abs(res.camera.focal_px / WCAM04_FOCAL_PX - 1) < 0.03
        assert 0.15 < res.inliers.mean() < 0.25  # ~18 % of the pairs fit
        assert res.rmse_px < 1.0
        centres.append(res.camera.C)
    assert np.ptp(np.array(centres), axis=0).max() < 0.01  # the same camera for every seed


def test_ransac_with_fixed_focal_length_from_the_approximate_camera():
    scene = outlier_scene(13, n=400, inlier_ratio=0.3)
    cam = scene.camera
    approx = approximate_camera(cam, 13)
    approx.K[0, 0] = approx.K[1, 1] = cam.focal_px  # the focal length is known
    o = approx.C.copy()
    res = ransac_camera(
        scene.px,
        scene.xyz - o,
        cam.width,
        cam.height,
        4.0,
        origin=o,
        approx=approx,
        fit_focal=False,
        seed=1,
    )
    assert res.camera.focal_px == pytest.approx(cam.focal_px, rel=1e-12)
    assert np.mean(res.inliers[scene.inlier]) > 0.97
    assert np.linalg.norm(res.camera.C - cam.C) < 1.0


def test_ransac_stops_at_its_time_budget_and_says_so(caplog):
    scene = outlier_scene(14, n=400, inlier_ratio=0.2)
    o = np.median(scene.xyz, axis=0)
    with caplog.at_level(logging.WARNING, logger="timelapse_velocity.resection_ransac"):
        res = ransac_camera(
            scene.px,
            scene.xyz - o,
            scene.camera.width,
            scene.camera.height,
            4.0,
            origin=o,
            options=RansacOptions(time_budget_s=0.0),
        )
    assert res is None or (res.stopped_by == "time budget" and res.draws == 128)
    assert any("time budget" in r.getMessage() for r in caplog.records)
