"""NCC kernels (tracking/similarity.py) and neighbour coherence (tracking/coherence.py)
against plain numpy on random data."""

import warnings

import numpy as np

from timelapse_velocity.tracking import coherence, similarity


def test_ncc_two_equals_numpy_ncc():
    rng = np.random.default_rng(3)
    n, k = 400, 441
    templ0 = rng.normal(100, 20, (n, k)).astype(np.float32)
    templl = rng.normal(100, 20, (n, k)).astype(np.float32)
    rows = rng.choice(n, 250, replace=False)  # one window per template
    # windows: a template seen with another gain and offset, plus noise
    win = (1.7 * templ0[rows] - 30 + rng.normal(0, 8, (250, k))).astype(np.float32)
    win[:5] = 77.0  # flat windows
    z0, zl = similarity.unit_rows(templ0), similarity.unit_rows(templl)
    # the windows in another order (pick), unit rows written to the rows of their templates
    m = len(rows)
    order = rng.permutation(m)
    shuffled = np.empty_like(win)
    shuffled[order] = win
    out = np.full((n, k), 9.0, np.float32)
    c0, cl = similarity.ncc_two(shuffled, order.astype(np.int64), z0, zl, rows, out)
    unit = out[rows]
    assert np.all(np.delete(out, rows, axis=0) == 9.0)  # other rows untouched
    want0 = similarity.ncc(win, templ0[rows])
    wantl = similarity.ncc(win, templl[rows])
    assert np.abs(c0 - want0).max() <= 1e-5 and np.abs(cl - wantl).max() <= 1e-5
    assert np.all(c0[:5] == 0) and np.all(unit[:5] == 0)  # flat: NCC 0, not NaN
    assert np.median(c0[5:]) > 0.9 and abs(np.median(cl[5:])) < 0.1
    norms = np.linalg.norm(unit[5:], axis=1)
    assert np.abs(norms - 1).max() <= 1e-5 and np.abs(unit[5:].mean(axis=1)).max() <= 1e-6


def _median_step_numpy(nbr, idx, ref, step, k):
    n = len(ref)
    cand = nbr[idx]
    real = cand < n
    cand = np.where(real, cand, 0)
    use = real & ref[cand]
    use &= np.cumsum(use, axis=1) <= k
    steps = np.where(use[..., None], step[cand], np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(steps, axis=1)
    med[use.sum(axis=1) < 3] = np.nan
    return med


def test_median_step_equals_numpy_nanmedian():
    rng = np.random.default_rng(1)
    n = 3000
    q = rng.uniform(0, 2000, (n, 2))
    nbr = coherence.neighbours(q, 16, 80.0)
    ref = rng.random(n) < 0.6
    step = rng.normal(0, 1, (n, 2))
    step[rng.random(n) < 0.05] = np.nan
    idx = np.arange(n)
    got = coherence.median_step(nbr, idx, ref, step, 8)
    want = _median_step_numpy(nbr, idx, ref, step, 8)
    assert np.array_equal(np.isnan(got), np.isnan(want))
    assert 0.5 < np.isfinite(got).mean() < 1.0  # both cases occur
    assert np.nanmax(np.abs(got - want)) == 0.0


def test_neighbours_nearest_first_within_radius():
    q = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [100.0, 0.0]])
    nb = coherence.neighbours(q, 3, 10.0)
    assert nb.tolist() == [[1, 2, 4], [0, 2, 4], [1, 0, 4], [4, 4, 4]]


def test_coherent_accepts_the_step_of_the_neighbours():
    gx, gy = np.meshgrid(np.arange(10.0) * 20, np.arange(10.0) * 20)
    q = np.column_stack([gx.ravel(), gy.ravel()])
    nbr = coherence.neighbours(q, 16, 80.0)
    step = np.tile([1.0, -0.5], (len(q), 1))
    step[44] = [1.3, -0.4]  # within 0.75 px + 1/4
    step[55] = [3.0, 1.0]  # 2.5 px off
    ref = np.ones(len(q), bool)
    ref[[44, 55]] = False
    ok = coherence.coherent(nbr, np.array([44, 55]), ref, step, k=8, tolerance_px=0.75)
    assert ok.tolist() == [True, False]


def test_copy_rows_equals_fancy_index_assignment():
    rng = np.random.default_rng(3)
    src = rng.random((50, 441), dtype=np.float32)
    dst = rng.random((80, 441), dtype=np.float32)
    want = dst.copy()
    d_rows, s_rows = rng.choice(80, 30, replace=False), rng.integers(0, 50, 30)
    want[d_rows] = src[s_rows]
    similarity.copy_rows(dst, d_rows.astype(np.int64), src, s_rows.astype(np.int64))
    assert np.array_equal(dst, want)
