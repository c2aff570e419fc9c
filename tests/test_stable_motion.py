"""Residual motion of the stable ground from stable-area tracks (stable_motion.py): each
model recovers a known residual warp on tracks with noise, losses and outliers, and "auto"
keeps the paper's shift unless a richer model predicts held-out stable tracks better."""

import numpy as np
import pytest

from timelapse_velocity.errors import InputError
from timelapse_velocity.stabilize import apply_homography
from timelapse_velocity.stable_motion import MIN_ENCLOSED, MODELS, enclosed_share, fit_stable_motion

W, H = 2048, 1536
#: the moving area (x0, y0, x1, y1) px: off the image centre, as a lobe below a ridge
MOVING_BOX = (0.6 * W, 0.55 * H, 0.9 * W, 0.9 * H)


def _warp(rng, kind):
    """A residual warp (3, 3) reference px -> frame px of a stabilised frame: a sub-pixel
    shift, or a rotation about a far point / a perspective tilt of ~1 px at the corners."""
    M = np.eye(3)
    M[:2, 2] = rng.uniform(-0.6, 0.6, 2)
    if kind == "rotation":
        a = rng.choice([-1, 1]) * rng.uniform(4e-4, 8e-4)  # rad: 0.4-0.8 px at 1000 px
        c = np.array([W / 2, H / 2])
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        M[:2, :2] = R
        M[:2, 2] += c - R @ c
    elif kind == "perspective":
        M[2, :2] = rng.choice([-1, 1], 2) * rng.uniform(4e-7, 8e-7, 2)
        M[:2, 2] -= M[2, :2] @ np.array([W / 2, H / 2]) * np.array([W / 2, H / 2])
    return M


def _scene(seed, kind, *, stable_box=(0, 0, W, H), n=800, noise=0.08):
    """Tracks (3, n, 2) stabilised px over 3 frames: stable points in ``stable_box`` (x0,
    y0, x1, y1) less the moving area, moving points in :data:`MOVING_BOX` (2 px per
    frame); frames 1 and 2 carry residual warps of ``kind``. Returns xy, stable (n,), the
    true warps (3, 3, 3), the moving points' true corrected positions (3, m, 2)."""
    rng = np.random.default_rng(seed)
    n_st = int(0.7 * n)
    x0, y0, x1, y1 = stable_box
    mx0, my0, mx1, my1 = MOVING_BOX
    st = np.empty((0, 2))
    while len(st) < n_st:  # stable ground: the box less the moving area
        p = np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)])
        inside = (p[:, 0] > mx0) & (p[:, 0] < mx1) & (p[:, 1] > my0) & (p[:, 1] < my1)
        st = np.vstack([st, p[~inside]])
    st = st[:n_st]
    mv = np.column_stack([rng.uniform(mx0, mx1, n - n_st), rng.uniform(my0, my1, n - n_st)])
    ref = np.vstack([st, mv])
    stable = np.arange(n) < n_st
    warps = np.stack([np.eye(3), _warp(rng, kind), _warp(rng, kind)])
    true = np.stack([ref + (~stable)[:, None] * [2.0 * s, 1.0 * s] for s in range(3)])
    xy = np.stack([apply_homography(warps[s], true[s]) for s in range(3)])
    xy[1:] += rng.normal(0, noise, xy[1:].shape)
    xy[1, rng.choice(n_st, 40, replace=False)] = np.nan  # lost
    bad = rng.choice(n_st, 30, replace=False)
    xy[2, bad] += rng.uniform(3, 9, (30, 2))  # stable-labelled points that moved
    return xy, stable, warps, true[:, ~stable]


def _moving_error(fit, xy, stable, true_moving):
    """Median error (px) of the corrected moving points in frames 1 and 2."""
    corrected = fit.apply(xy)[:, ~stable]
    return float(np.nanmedian(np.linalg.norm(corrected[1:] - true_moving[1:], axis=2)))


@pytest.mark.parametrize("seed", range(4))
def test_shift_model_recovers_a_shift(seed):
    xy, stable, warps, true_mv = _scene(seed, "shift")
    fit = fit_stable_motion(xy, stable, "shift")
    assert fit.models == ("", "shift", "shift")
    np.testing.assert_allclose(fit.corrections[0], np.eye(3))
    # the correction undoes the warp's shift to the noise's median error (0.08 px / sqrt(n))
    np.testing.assert_allclose(fit.corrections[1:, :2, 2], -warps[1:, :2, 2], atol=0.02)
    assert _moving_error(fit, xy, stable, true_mv) <= 0.12  # the 0.08 px noise per axis


@pytest.mark.parametrize("seed", range(10, 16))
@pytest.mark.parametrize("kind", ["rotation", "perspective"])
def test_auto_recovers_a_warp_the_shift_leaves(seed, kind):
    xy, stable, _, true_mv = _scene(seed, kind)
    shift = _moving_error(fit_stable_motion(xy, stable, "shift"), xy, stable, true_mv)
    fit = fit_stable_motion(xy, stable, "auto")
    auto = _moving_error(fit, xy, stable, true_mv)
    assert all(m in ("affine", "homography") for m in fit.models[1:]), fit.models
    # the noise alone gives ~0.09 px; a shift leaves the warp's rotation / tilt
    assert auto <= 0.12, (auto, shift)
    assert shift >= auto + 0.05, (auto, shift)


@pytest.mark.parametrize("seed", range(20, 26))
def test_auto_keeps_the_shift_when_the_residual_is_a_shift(seed):
    xy, stable, _, true_mv = _scene(seed, "shift")
    fit = fit_stable_motion(xy, stable, "auto")
    assert fit.models[1:].count("shift") >= 1, fit.models
    shift = _moving_error(fit_stable_motion(xy, stable, "shift"), xy, stable, true_mv)
    assert _moving_error(fit, xy, stable, true_mv) <= shift + 0.01


@pytest.mark.parametrize("seed", range(30, 36))
def test_auto_does_not_extrapolate_from_a_small_stable_area(seed):
    # stable ground in one corner only: a homography fitted there is unconstrained over the
    # moving area; "auto" must not do worse there than the shift by more than the noise
    xy, stable, _, true_mv = _scene(seed, "shift", stable_box=(0, 0, 0.2 * W, 0.2 * H))
    shift = _moving_error(fit_stable_motion(xy, stable, "shift"), xy, stable, true_mv)
    auto = _moving_error(fit_stable_motion(xy, stable, "auto"), xy, stable, true_mv)
    assert auto <= shift + 0.05, (auto, shift)


def test_each_model_fits_exactly_on_exact_tracks():
    rng = np.random.default_rng(3)
    ref = rng.uniform(0, [W, H], (200, 2))
    for model, kind in zip(MODELS, ["shift", "rotation", "perspective"]):
        M = _warp(rng, kind)
        xy = np.stack([ref, apply_homography(M, ref)])
        fit = fit_stable_motion(xy, np.ones(200, bool), model)
        assert fit.models[1] == model
        np.testing.assert_allclose(fit.apply(xy)[1], ref, atol=1e-4)  # cv2 DLT: ~1e-5 px


def test_too_few_stable_points_leave_the_frame_uncorrected_or_simpler():
    rng = np.random.default_rng(4)
    ref = rng.uniform(0, [W, H], (30, 2))
    xy = np.stack([ref, ref + 0.5, ref - 0.3])
    stable = np.zeros(30, bool)
    stable[:4] = True  # < 5: no correction
    fit = fit_stable_motion(xy, stable, "homography")
    assert fit.models == ("", "", "") and (fit.corrections == np.eye(3)).all()
    stable[:14] = True  # 14 points: too few for a homography, enough for an affine
    fit = fit_stable_motion(xy, stable, "homography")
    assert fit.models[1:] == ("affine", "affine")
    np.testing.assert_allclose(fit.apply(xy)[1:], np.stack([ref, ref]), atol=1e-6)


def test_bad_input_names_the_key():
    xy = np.zeros((3, 10, 2))
    with pytest.raises(InputError, match="shift_model"):
        fit_stable_motion(xy, np.ones(10, bool), "spline")
    with pytest.raises(InputError, match=r"\(S, N, 2\)"):
        fit_stable_motion(xy, np.ones(9, bool))


@pytest.mark.parametrize("seed", range(40, 46))
def test_auto_takes_no_homography_where_it_would_extrapolate(seed):
    # a perspective residual seen only by stable ground in the top-left corner: the moving
    # area lies outside the stable tracks' hull, so "auto" may not take a homography there
    # (with MIN_ENCLOSED = 0 all six seeds take one in both frames)
    xy, stable, _, true_mv = _scene(seed, "perspective", stable_box=(0, 0, 0.45 * W, 0.45 * H))
    fit = fit_stable_motion(xy, stable, "auto")
    assert "homography" not in fit.models, fit.models
    # surrounded (stable ground all over the image): the same residual may take it
    xy, stable, _, _ = _scene(seed, "perspective")
    assert enclosed_share(xy[0, stable], xy[0, ~stable]) >= MIN_ENCLOSED
