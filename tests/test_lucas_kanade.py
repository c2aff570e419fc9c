"""numba Lucas-Kanade kernels (tracking/lucas_kanade.py) against exact sub-pixel shifts and
against OpenCV's calcOpticalFlowPyrLK, which implements the same algorithm."""

import cv2
import numpy as np
import pytest

from timelapse_velocity.tracking import brightness, grid_queries
from timelapse_velocity.tracking import lucas_kanade as lk
from timelapse_velocity.tracking.klt import KLTTracker

SHIFT = np.array([2.37, -1.61])  # px, exact: the second image is the first moved by this


def textured(width=480, height=360, seed=3):
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.normal(size=(height, width)).astype(np.float32), (0, 0), 2.0)
    return np.clip(128 + 40 * noise / noise.std(), 0, 255).astype(np.float32)


def shifted_pair(shift=SHIFT):
    base = textured()
    h, w = base.shape
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    moved = cv2.remap(
        base,
        gx - np.float32(shift[0]),
        gy - np.float32(shift[1]),
        cv2.INTER_CUBIC,
        borderMode=cv2.BORDER_REFLECT,
    )
    to8 = lambda a: np.clip(np.rint(a), 0, 255).astype(np.uint8)  # noqa: E731
    return to8(base), to8(moved)


@pytest.fixture(scope="module")
def pair():
    a, b = shifted_pair()
    q = grid_queries(a.shape[1], a.shape[0], 300, margin=20)
    return a, b, q


@pytest.mark.parametrize("level, start_off", [(0, (0.6, -0.4)), (2, (-2.37, 1.61))])
def test_recovers_exact_subpixel_shift(pair, level, start_off):
    a, b, q = pair
    guess = q + SHIFT + np.array(start_off)
    p1, st, patch = lk.track(
        lk.Pyramid(a), lk.Pyramid(b), q, guess, half=10, max_level=level, iterations=20, eps=0.01
    )
    err = np.linalg.norm(p1 - q - SHIFT, axis=1)
    assert st.mean() >= 0.99
    # bilinear interpolation and 8-bit images bias LK by a few 1/100 px (OpenCV's: the same)
    assert np.median(err[st]) <= 0.05
    assert np.percentile(err[st], 95) <= 0.08
    # the returned patch is the second image's window at the result: it matches the first
    # image's window at the query (NCC close to 1)
    t0 = lk.Templates(lk.Pyramid(a), q, 10).T
    ncc = [np.corrcoef(t0[i], patch[i])[0, 1] for i in np.flatnonzero(st)]
    assert np.median(ncc) >= 0.99


def test_agrees_with_opencv(pair):
    a, b, q = pair
    guess = q + np.array([1.5, -1.0])
    p1, st, _ = lk.track(
        lk.Pyramid(a), lk.Pyramid(b), q, guess, half=10, max_level=1, iterations=8, eps=0.03
    )
    c1, cs, _ = cv2.calcOpticalFlowPyrLK(
        a,
        b,
        q.astype(np.float32).reshape(-1, 1, 2),
        guess.astype(np.float32).reshape(-1, 1, 2),
        winSize=(21, 21),
        maxLevel=1,
        criteria=(3, 8, 0.03),
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    cs = cs.ravel().astype(bool)
    both = st & cs
    assert both.mean() >= 0.98
    d = np.linalg.norm(p1 - c1.reshape(-1, 2), axis=1)[both]
    assert np.median(d) <= 0.005  # OpenCV works in fixed point (1/16384 px weights)
    assert np.percentile(d, 99) <= 0.05


def test_cached_templates_give_the_same_result(pair):
    a, b, q = pair
    guess = q + SHIFT + 0.3
    p1, st, patch = lk.track(
        lk.Pyramid(a), lk.Pyramid(b), q, guess, half=10, max_level=0, iterations=8, eps=0.03
    )
    tm = lk.Templates(lk.Pyramid(a), q, 10)
    rows = np.arange(len(q))[::-1].copy()  # any subset, any order
    c1, cs, cpatch = tm.track(rows, lk.Pyramid(b), guess[rows], iterations=8, eps=0.03)
    assert np.array_equal(c1, p1[rows]) and np.array_equal(cs, st[rows])
    assert np.array_equal(cpatch, patch[rows])


def test_unusable_points_fail_without_crashing():
    a, b = shifted_pair()
    h, w = a.shape
    flat = np.full_like(a, 90)
    q = np.array(
        [
            [-5.0, 10.0],
            [np.nan, 3.0],
            [w + 3.0, 10.0],
            [0.0, 0.0],
            [w - 1.0, h - 1.0],
            [200.0, 150.0],
        ]
    )
    guess = q + SHIFT
    guess[5] = [np.inf, 1.0]
    _, st, _ = lk.track(
        lk.Pyramid(a), lk.Pyramid(b), q, guess, half=10, max_level=2, iterations=8, eps=0.03
    )
    assert not st[[0, 1, 2, 5]].any()
    _, st, _ = lk.track(
        lk.Pyramid(flat),
        lk.Pyramid(b),
        q[[3, 4]],
        guess[[3, 4]],
        half=10,
        max_level=0,
        iterations=8,
        eps=0.03,
    )
    assert not st.any()  # flat window: no gradient


def test_gain_offset_matches_opencv_resize():
    rng = np.random.default_rng(0)
    gray = rng.integers(0, 256, (301, 419), dtype=np.uint8)
    gain = rng.uniform(0.2, 3.0, (75, 104)).astype(np.float32)
    offset = rng.uniform(-80, 120, (75, 104)).astype(np.float32)
    got = brightness.apply_gain_offset(gray, gain, offset, np.empty_like(gray))
    G = cv2.resize(gain, (419, 301), interpolation=cv2.INTER_LINEAR)
    B = cv2.resize(offset, (419, 301), interpolation=cv2.INTER_LINEAR)
    ref = np.clip(np.rint(gray * G.astype(np.float64) + B), 0, 255)
    d = np.abs(got.astype(float) - ref)
    assert d.max() <= 1 and (d > 0).mean() <= 0.01  # rounding at .5 only


def test_quarter_resolution_equals_opencv_area_resize():
    rng = np.random.default_rng(1)
    for shape in [(768, 1024), (8, 12), (4, 4), (301, 419), (6, 9)]:
        gray = rng.integers(0, 256, shape, dtype=np.uint8)
        ref = cv2.resize(gray, (shape[1] // 4, shape[0] // 4), interpolation=cv2.INTER_AREA)
        assert np.array_equal(brightness.quarter(gray), ref), shape


def test_local_normalisation_follows_its_definition():
    """128 + 40 (I - mean) / (std + 2), mean and std of 4x4 block means over 3x3 blocks
    (15 px boxes), upsampled bilinearly: against the same steps in NumPy/OpenCV."""
    rng = np.random.default_rng(2)
    h, w = 240, 320
    yy, xx = np.mgrid[0:h, 0:w]
    gray = np.clip(60 + 0.3 * xx + 30 * np.sin(yy / 7.0) + rng.normal(0, 8, (h, w)), 0, 255).astype(
        np.uint8
    )
    got = brightness.normalize_frame(gray, "local", 15)
    small = cv2.resize(gray, (w // 4, h // 4), interpolation=cv2.INTER_AREA).astype(np.float64)
    mean = cv2.boxFilter(small, -1, (3, 3), borderType=cv2.BORDER_REFLECT)
    var = np.maximum(
        cv2.boxFilter(small**2, -1, (3, 3), borderType=cv2.BORDER_REFLECT) - mean**2, 0
    )
    gain = 40 / (np.sqrt(var) + 2)
    G = cv2.resize(gain, (w, h), interpolation=cv2.INTER_LINEAR)
    B = cv2.resize(128 - mean * gain, (w, h), interpolation=cv2.INTER_LINEAR)
    ref = np.clip(np.rint(gray * G + B), 0, 255)
    d = np.abs(got.astype(float) - ref)
    assert d.max() <= 1 and (d > 0).mean() <= 0.01  # float32 rounding only
    assert abs(got.mean() - 128) < 8 and 25 < got.std() < 55


def test_klt_backends_agree():
    """The tracker with the numba kernels and with OpenCV's LK: same tracks within the
    fixed-point difference."""
    a, _ = shifted_pair()
    frames = [shifted_pair(SHIFT * k / 3)[1] for k in range(5)]
    q = grid_queries(a.shape[1], a.shape[0], 200, margin=30)
    r_n = KLTTracker(lk_backend="numba").track(frames, q)
    r_c = KLTTracker(lk_backend="opencv").track(frames, q)
    both = r_n.valid & r_c.valid
    assert both[1:].mean() >= 0.97
    d = np.linalg.norm(r_n.xy - r_c.xy, axis=2)[both]
    assert np.median(d) <= 0.01
    true = q[None] + (SHIFT[None] * np.arange(5)[:, None] / 3)[:, None]
    err = np.linalg.norm(r_n.xy - true, axis=2)[r_n.valid]
    assert np.median(err) <= 0.05


def test_unknown_backend_named():
    from timelapse_velocity.errors import InputError

    with pytest.raises(InputError, match="lk_backend"):
        KLTTracker(lk_backend="cuda")


def test_kernels_work_without_a_numba_cache_location():
    """A read-only installation with no writable home gives numba no cache location: the
    kernels are then compiled per process instead of failing at import (a fresh Python
    where numba finds no locator)."""
    import subprocess
    import sys

    code = (
        "import numba.core.caching as c\n"
        "impl = getattr(c, 'CacheImpl', None) or getattr(c, '_CacheImpl')\n"
        "impl._locator_classes = []\n"  # no cache location anywhere
        "import numpy as np\n"
        "from timelapse_velocity.tracking import lucas_kanade as lk\n"
        "from timelapse_velocity import georeference\n"
        "img = (np.random.default_rng(0).random((120, 160)) * 255).astype(np.uint8)\n"
        "q = np.array([[80.0, 60.0]])\n"
        "p, st, _ = lk.track(lk.Pyramid(img), lk.Pyramid(img), q, q + 0.6, half=10,\n"
        "                    max_level=1, iterations=20, eps=0.01)\n"
        "print(bool(st[0]), float(abs(p - q).max()))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    ok, err = r.stdout.split()
    assert ok == "True" and float(err) < 0.01  # same image: back to the query
