"""Query layouts, batch layout, patch medians, masks and the tracker registry."""

import numpy as np
import pytest
from conftest import REAL as REAL_DATA  # tests/ is on sys.path

from timelapse_velocity.errors import ConfigError, InputError
from timelapse_velocity.tracking import (
    FLAG_FB_FAIL,
    FLAG_INTERPOLATED,
    FLAG_LOST,
    FLAG_UNSTABLE_FRAME,
    TrackResult,
    batch_ranges,
    default_mask,
    grid_queries,
    make_tracker,
    patch_flags,
    patch_median,
    patch_queries,
)

AUTHORS_GRID = REAL_DATA / "authors_pips_tracks/m220606170502705_raw_points1.txt"


def test_grid_reproduces_paper_formula():
    q = grid_queries(2048, 1536, 2025)
    i = np.arange(45)
    x = 8 + i / 44 * (2048 - 16)
    y = 8 + i / 44 * (1536 - 16)
    assert q.shape == (2025, 2)
    np.testing.assert_allclose(q[:45, 0], x, atol=1e-9)
    np.testing.assert_allclose(q[::45, 1], y, atol=1e-9)
    np.testing.assert_allclose(q[46], [x[1], y[1]], atol=1e-9)


@pytest.mark.real
def test_grid_matches_authors_query_file():
    if not AUTHORS_GRID.exists():
        pytest.skip(f"real data absent: {AUTHORS_GRID}")
    authors = np.loadtxt(AUTHORS_GRID)
    np.testing.assert_allclose(
        grid_queries(2048, 1536, 2025), authors, atol=1e-4
    )  # file is float32


def test_grid_non_square_and_mask():
    q = grid_queries(400, 300, 2000)
    assert abs(len(q) - 2000) <= 60
    mask = np.zeros((300, 400), bool)
    mask[150:, :] = True  # lower half usable
    qm = grid_queries(400, 300, 500, mask=mask)
    assert abs(len(qm) - 500) <= 25
    assert (qm[:, 1] >= 149.5).all()
    with pytest.raises(InputError):
        grid_queries(400, 300, 10, mask=np.ones((10, 10), bool))


def test_patch_queries_and_median():
    pts = np.array([[10.0, 20.0], [50.0, 60.0]])
    pq = patch_queries(pts, patch=5, spacing=1.0)
    assert pq.shape == (50, 2)
    np.testing.assert_allclose(pq[:25].mean(axis=0), pts[0])
    np.testing.assert_allclose(pq[12], pts[0])  # centre of the first patch
    # three frames: patch 0 moves by (1, 2) with one outlier and one NaN; patch 1 still
    xy = np.stack([pq, pq + [1.0, 2.0], pq + [2.0, 4.0]])
    xy[1:, 25:] = pq[25:]
    xy[1, 3] = [500.0, 500.0]
    xy[2, 4] = np.nan
    med = patch_median(xy, 5)
    np.testing.assert_allclose(med[:, 0], [[10, 20], [11, 22], [12, 24]], atol=1e-12)
    np.testing.assert_allclose(med[:, 1], [[50, 60]] * 3, atol=1e-12)


def test_patch_flags_lost_only_without_a_majority():
    """A 5 x 5 patch whose median rests on at least 13 usable points is usable, whatever the
    other 12 did; with 12 or fewer it is lost. Other bits are the union of its points'."""
    xy = np.zeros((4, 50, 2))
    fl = np.zeros((4, 50), np.uint8)
    fl[1, :12] = FLAG_LOST  # frame 1: 13 of patch 0 usable
    fl[1, 12] = FLAG_FB_FAIL
    fl[2, :13] = FLAG_LOST  # frame 2: 12 usable
    xy[3, :6] = np.nan  # frame 3: 6 NaN + 7 in an unstable frame
    fl[3, 6:13] = FLAG_UNSTABLE_FRAME
    fl[3, 30] = FLAG_INTERPOLATED  # patch 1: one interpolated point
    out = patch_flags(fl, xy, 5)
    assert out.shape == (4, 2)
    assert out[0].tolist() == [0, 0]
    assert out[1, 0] == FLAG_FB_FAIL  # usable, not lost
    assert out[2, 0] & FLAG_LOST
    assert out[3, 0] & FLAG_LOST and out[3, 0] & FLAG_UNSTABLE_FRAME
    assert out[3, 1] == FLAG_INTERPOLATED and not out[:3, 1].any()
    with pytest.raises(InputError, match="multiple of 25"):
        patch_flags(fl[:, :30], xy[:, :30], 5)


@pytest.mark.parametrize(
    "n, b, overlap, expected",
    [
        (19, 19, 1, [(0, 19)]),
        (21, 19, 1, [(0, 19), (18, 21)]),
        (21, 19, 0, [(0, 19), (19, 21)]),
        (20, 19, 0, [(0, 19)]),  # 1-frame tail dropped
        (37, 19, 1, [(0, 19), (18, 37)]),
        (10, 4, 1, [(0, 4), (3, 7), (6, 10)]),
        (1, 19, 1, []),
    ],
)
def test_batch_ranges(n, b, overlap, expected):
    assert batch_ranges(n, b, overlap) == expected


def test_batch_ranges_cover_every_interval():
    for n in range(2, 60):
        covered = set()
        for s, e in batch_ranges(n, 7, 1):
            covered |= {(k, k + 1) for k in range(s, e - 1)}
        assert covered == {(k, k + 1) for k in range(n - 1)}


def test_default_mask_banner_and_sky():
    rng = np.random.default_rng(0)
    img = np.full((300, 400), 240, np.uint8)  # bright flat sky
    img[120:] = rng.integers(40, 200, (180, 400))  # textured ground
    img[:12] = 10  # dark banner
    m = default_mask(img)
    assert not m[:12].any()
    assert not m[20:100].any()  # sky excluded
    assert m[140:].mean() > 0.95  # ground kept


def test_make_tracker_registry():
    tr = make_tracker("klt", win=25)
    assert tr.options.win == 25
    with pytest.raises(ConfigError):
        make_tracker("nope")
    with pytest.raises(InputError):
        make_tracker("klt", no_such_option=1)


def test_trackresult_shapes_checked():
    with pytest.raises(InputError):
        TrackResult(np.zeros((3, 4, 2)), np.zeros((3, 5)), np.zeros((3, 4)))
