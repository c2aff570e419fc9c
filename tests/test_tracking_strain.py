"""Deforming windows (``tracking/strain.py``, ``lucas_kanade.WarpedTemplates``): the local
affine motion fitted to the neighbours, and LK that follows a strained texture with it.

Truth: frames made from one random texture by exact affine maps (cv2.remap, cubic), so every
frame-0 pixel's position in a later frame is known to ~0.01 px."""

import cv2
import numpy as np
import pytest

from timelapse_velocity.tracking import make_tracker
from timelapse_velocity.tracking.coherence import neighbours
from timelapse_velocity.tracking.lucas_kanade import Pyramid, Templates, WarpedTemplates
from timelapse_velocity.tracking.strain import local_jacobians

W, H = 360, 280
CENTRE = np.array([W / 2, H / 2])


def texture(seed=0, sigma=1.6):
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.normal(size=(H, W)).astype(np.float32), (0, 0), sigma)
    noise = (noise - noise.mean()) / noise.std()
    return np.clip(128 + 40 * noise, 0, 255).astype(np.float32)


def affine_frame(base, A, b):
    """Frame where the frame-0 pixel x appears at A (x - CENTRE) + CENTRE + b (uint8)."""
    gx, gy = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    dst = np.stack([gx, gy], axis=-1) - CENTRE - b
    src = dst @ np.linalg.inv(A).T + CENTRE
    out = cv2.remap(
        base,
        src[..., 0].astype(np.float32),
        src[..., 1].astype(np.float32),
        cv2.INTER_CUBIC,
        borderMode=cv2.BORDER_REFLECT,
    )
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def moved(q, A, b):
    return (q - CENTRE) @ A.T + CENTRE + b


def grid(step=12, margin=40):
    g = np.mgrid[margin : H - margin + 1 : step, margin : W - margin + 1 : step]
    return g.reshape(2, -1).T[:, ::-1].astype(float)


def test_local_jacobians_recover_an_affine_motion():
    """Exact positions -> J to 1e-9; 0.05 px noise -> J within 0.01 (8 neighbours a 12 px
    grid step apart); fewer than 4 points or points on one line -> not fitted."""
    q = grid()
    A = np.array([[1.08, 0.12], [-0.05, 0.93]])
    p = moved(q, A, np.array([3.3, -1.7]))
    nbr = neighbours(q, 16, 80.0)
    idx = np.arange(len(q))
    J, ok = local_jacobians(q, p, nbr, np.ones(len(q), bool), idx, k=8)
    assert ok.all() and np.abs(J - A).max() < 1e-9
    noisy = p + np.random.default_rng(1).normal(0, 0.05, p.shape)
    J, ok = local_jacobians(q, noisy, nbr, np.ones(len(q), bool), idx, k=8)
    assert ok.all() and np.percentile(np.abs(J - A).max(axis=(1, 2)), 95) < 0.01
    # only the point and two neighbours have positions: no fit, identity
    have = np.zeros(len(q), bool)
    have[nbr[0, :2]] = have[0] = True
    J, ok = local_jacobians(q, p, nbr, have, np.array([0]), k=8)
    assert not ok[0] and np.array_equal(J[0], np.eye(2))
    # points on one line
    line = np.column_stack([np.arange(20.0) * 5, np.full(20, 50.0)])
    J, ok = local_jacobians(line, line + 1, neighbours(line, 8, 80.0), np.ones(20, bool), [5], k=8)
    assert not ok[0]


def test_deformed_window_follows_a_sheared_texture():
    """One LK from frame 0 into a frame sheared and stretched by 12-15 % around each point:
    with the window warped by the true local motion the median error is below 0.03 px and
    under half the square window's; an identity warp gives the square window's result."""
    base = texture()
    A = np.array([[1.12, 0.15], [0.04, 0.9]])
    b = np.array([4.2, -2.6])
    f0, f1 = np.clip(np.rint(base), 0, 255).astype(np.uint8), affine_frame(base, A, b)
    q = grid()
    true = moved(q, A, b)
    guess = true + 0.8  # as a prediction would be, off by a pixel
    pyr0, pyr1 = Pyramid(f0), Pyramid(f1)
    kw = {"iterations": 20, "eps": 0.001, "max_level": 0}
    idx = np.arange(len(q))
    p_sq, st_sq, _ = Templates(pyr0, q, 10).track(idx, pyr1, guess, **kw)
    jinv = np.repeat(np.linalg.inv(A)[None], len(q), axis=0)
    p_w, st_w, _ = WarpedTemplates(pyr0, q, jinv, 10).track(idx, pyr1, guess, **kw)
    e_sq = np.linalg.norm(p_sq - true, axis=1)[st_sq]
    e_w = np.linalg.norm(p_w - true, axis=1)[st_w]
    assert st_w.mean() > 0.95
    assert np.median(e_w) < 0.03
    assert np.median(e_w) < 0.5 * np.median(e_sq)
    # an identity warp is the square window (bilinear samples at the same positions)
    eye = np.repeat(np.eye(2)[None], len(q), axis=0)
    p_i, st_i, _ = WarpedTemplates(pyr0, q, eye, 10).track(idx, pyr1, guess, **kw)
    assert np.array_equal(st_i, st_sq)
    assert np.abs(p_i - p_sq)[st_sq].max() < 1e-3


@pytest.mark.parametrize("seed", [0, 7])
def test_tracker_drifts_less_on_ground_that_deforms(seed):
    """The KLT tracker through 8 frames of a texture whose strain grows by 2-3 % a frame
    (18 % shear by the last): with deforming windows (default) the median error in the last
    frame is below 0.1 px and under 0.3 times that with square windows
    (``strain_neighbours=0``); > 95 % of the points are followed."""
    base = texture(seed)
    step = np.array([[0.02, 0.025], [0.008, -0.015]])
    frames, mats, shifts = [], [], []
    for t in range(8):
        A, b = np.eye(2) + t * step, np.array([0.9, 0.4]) * t
        frames.append(affine_frame(base, A, b))
        mats.append(A)
        shifts.append(b)
    q = grid(step=14)
    true = moved(q, mats[-1], shifts[-1])
    err = {}
    for name, opts in (("deforming", {}), ("square", {"strain_neighbours": 0})):
        res = make_tracker("klt", **opts).track(frames, q)
        assert res.valid[-1].mean() > 0.95, name
        err[name] = float(np.nanmedian(np.linalg.norm(res.xy[-1] - true, axis=1)))
    assert err["deforming"] < 0.1  # measured 0.053 / 0.054 (square: 0.35 / 0.36)
    assert err["deforming"] < 0.3 * err["square"]
