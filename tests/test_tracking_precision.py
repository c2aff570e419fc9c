"""Matching precision (tracking/precision.py): the predicted per-axis sigma of KLT positions
against their measured scatter on textures with known sub-pixel motion and image noise."""

import numpy as np
import pytest

from timelapse_velocity.tracking import make_tracker
from timelapse_velocity.tracking.precision import match_sigma, template_statistics

W, H = 480, 360


def _texture(x, y, seed):
    """A band-limited random texture (grey levels, mean 128) evaluated at (x, y) px: exact
    at any sub-pixel shift (a sum of sinusoids of 4-24 px wavelengths)."""
    rng = np.random.default_rng(seed)
    out = np.full(np.broadcast(x, y).shape, 128.0)
    for _ in range(60):
        k = 2 * np.pi / rng.uniform(4, 24)
        a = rng.uniform(0, np.pi)
        phase = rng.uniform(0, 6.3)
        out += rng.uniform(4, 10) * np.sin(k * (np.cos(a) * x + np.sin(a) * y) + phase)
    return out


def _frames(seed, shift, noise):
    yy, xx = np.mgrid[0:H, 0:W].astype(float)
    rng = np.random.default_rng(seed + 1000)
    f0 = _texture(xx, yy, seed) + rng.normal(0, noise, (H, W))
    f1 = _texture(xx - shift[0], yy - shift[1], seed) + rng.normal(0, noise, (H, W))
    return [np.clip(f, 0, 255).astype(np.uint8) for f in (f0, f1)]


@pytest.mark.parametrize("seed", [3, 4, 5])
@pytest.mark.parametrize("noise", [6.0, 14.0])
@pytest.mark.parametrize("normalize", ["local", "clahe"])
def test_predicted_sigma_matches_the_scatter(seed, noise, normalize):
    shift = np.array([0.37, -0.21])
    frames = _frames(seed, shift, noise)
    g = np.mgrid[40 : W - 40 : 12, 40 : H - 40 : 12].reshape(2, -1).T.astype(float)
    tracker = make_tracker("klt", normalize=normalize)
    res = tracker.track(frames, g)
    err = res.xy[1] - (g + shift)
    ok = res.valid[1]
    assert ok.mean() > 0.9
    norm = tracker.match_normalization
    assert norm == (normalize, 15)
    var, trinv = template_statistics(frames[0], g, tracker.match_window, norm)
    sigma = match_sigma(res.quality, var, trinv, tracker.match_window)
    assert np.all(sigma[0][ok] == 0)  # frame 0 is the template itself
    measured = float(np.sqrt(np.mean(err[ok] ** 2)))  # per-axis RMS, px
    predicted = float(np.sqrt(np.mean(sigma[1][ok] ** 2)))
    print(f"noise {noise}: measured {measured:.4f} px, predicted {predicted:.4f} px")
    # the estimate ignores the noise's spatial correlation after the tracker's smoothing
    # and the uint8 rounding; measured predicted / scatter 0.82-0.98 (local), 0.77-0.95 (CLAHE)
    assert 0.7 * measured <= predicted <= 1.4 * measured


def test_flat_template_is_nan_and_a_better_match_is_more_precise():
    flat = np.full((64, 64), 100, np.uint8)
    var, trinv = template_statistics(flat, np.array([[32.0, 32.0], [-5.0, 3.0]]), 21)
    assert np.isnan(trinv).all()
    frames = _frames(7, (0.0, 0.0), 4.0)
    var, trinv = template_statistics(frames[0], np.array([[100.0, 100.0]]), 21)
    s = match_sigma(np.array([[0.99], [0.9], [0.5]]), var, trinv, 21)[:, 0]
    assert s[0] < s[1] < s[2]
    # sigma grows as sqrt(1 - NCC)
    np.testing.assert_allclose(s[1] / s[0], np.sqrt(0.1 / 0.01), rtol=1e-9)


def test_the_track_stage_reads_the_windows_as_the_tracker_normalised_them():
    from timelapse_velocity.tracking_stage import tracking_sigma

    frames = _frames(8, (0.3, 0.1), 6.0)
    g = np.mgrid[40 : W - 40 : 24, 40 : H - 40 : 24].reshape(2, -1).T.astype(float)
    quality = np.full((2, len(g)), 0.9)
    sig = {}
    for mode in ("local", "clahe"):
        tracker = make_tracker("klt", normalize=mode)
        sig[mode] = tracking_sigma(tracker, frames[0], g, quality)
        var, trinv = template_statistics(frames[0], g, 21, (mode, 15))
        np.testing.assert_allclose(sig[mode], match_sigma(quality, var, trinv, 21))
    assert np.nanmax(np.abs(sig["local"] - sig["clahe"])) > 1e-3  # not the same windows
