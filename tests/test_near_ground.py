"""Near-ground matches (near_ground.py): positions at full resolution from the reduced
images, only on the near ground, and the once-per-registration decision."""

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from timelapse_velocity.near_ground import NearGround, near_ground_matches
from timelapse_velocity.registration_quality import NEAR_GROUND_FACTOR
from timelapse_velocity.render import Rendering

H, W = 360, 480


def _texture(seed=0) -> np.ndarray:
    """(H, W, 3) uint8 blurred noise: texture coarse enough to survive a 4x reduction."""
    rng = np.random.default_rng(seed)
    g = cv2.GaussianBlur(rng.normal(128, 60, (H, W)).astype(np.float32), (0, 0), 3.0)
    g = cv2.normalize(g, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return np.dstack([g, g, g])


def _rendering(photo, shift, near_rows) -> Rendering:
    """The photo moved by ``shift`` (dx, dy) px as a rendering: ground at 50 m in the rows
    from ``near_rows`` down, 800 m above."""
    m = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    img = cv2.warpAffine(photo, m, (W, H), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    rng_m = np.full((H, W), 800.0, np.float32)
    rng_m[near_rows:] = 50.0
    valid = np.ones((H, W), bool)
    return Rendering(img, np.zeros((H, W, 3)), rng_m, valid)


@pytest.mark.parametrize("scale", [2, 4])
def test_matches_lie_on_the_near_ground_at_the_true_offset(scale):
    """A rendering 7.3 / -4.6 px off the photo: 99 % of the matches within 0.1 px of the
    reduced image of that offset (0.2 / 0.4 px), all within 0.2, the median within 0.025
    (0.05 / 0.1 px), only below the near rows (a half-pixel slip in the scaling back would show as
    0.5-1.5 px)."""
    photo = _texture()
    shift = (7.3, -4.6)
    m = near_ground_matches(photo, _rendering(photo, shift, 200), 100.0, scale=scale)
    assert len(m) > 50
    d = m.xy1 - m.xy0  # rendering - photo
    err = np.abs(d - shift).max(axis=1)
    assert np.percentile(err, 99) < 0.1 * scale and err.max() < 0.2 * scale, err.max()
    assert np.all(np.abs(np.median(d, axis=0) - shift) < 0.025 * scale)
    assert m.xy1[:, 1].min() >= 200 - scale  # on the near ground (rendering rows)


def test_no_near_ground_no_matches_and_the_mask_is_honoured():
    photo = _texture(1)
    r = _rendering(photo, (2.0, 1.0), 200)
    assert len(near_ground_matches(photo, r, 30.0)) == 0  # all ground at 50 m or more
    mask = np.ones((H, W), bool)
    mask[:, : W // 2] = False  # the photo's left half may not be matched
    m = near_ground_matches(photo, r, 100.0, mask=mask)
    assert len(m) > 20 and m.xy0[:, 0].min() > W // 2 - 20
    best = near_ground_matches(photo, r, 100.0, mask=mask, max_points=10)
    assert len(best) == 10 and best.score.min() >= np.sort(m.score)[-10]


def _visible(near_share, n=5000):
    """A rendering-like object whose valid pixels hold points at 50 m (``near_share`` of
    them) and 800 m from the origin."""
    k = int(n * near_share)
    ranges = np.r_[np.full(k, 50.0), np.full(n - k, 800.0)]
    xyz = np.column_stack([ranges, np.zeros(n), np.zeros(n)]).reshape(1, n, 3)
    return SimpleNamespace(valid=np.ones((1, n), bool), xyz=xyz)


def test_decision_is_taken_once_from_the_inliers_range():
    cam = SimpleNamespace(C=np.zeros(3))
    far_inliers = np.column_stack([np.linspace(700, 900, 50), np.zeros(50), np.zeros(50)])
    ng = NearGround()
    got = ng.decide(cam, _visible(0.3), far_inliers, 2)
    assert got == pytest.approx(NEAR_GROUND_FACTOR * np.percentile(far_inliers[:, 0], 2))
    assert ng.scale == 2
    # once the near ground is matched the inliers come nearer: the range stays
    assert ng.decide(cam, _visible(0.3), far_inliers * 0.05, 4) == got and ng.scale == 2
    # a little near ground (5 % <= the warning share) is not sought
    assert NearGround().decide(cam, _visible(0.05), far_inliers, 2) == 0.0


def test_search_widens_while_few_near_matches_are_inliers():
    ng = NearGround(range_m=300.0, scale=2, matches=(100, 200))
    assert not ng.escalate(30) and ng.scale == 2  # 30 % of them fit: the search reached
    assert ng.escalate(29) and ng.scale == 4  # fewer: twice the reduction, twice the reach
    assert ng.escalate(0) and ng.scale == 8
    assert not ng.escalate(0) and ng.scale == 8  # MAX_SCALE
    ng.matches = None
    assert not NearGround(range_m=300.0, scale=2).escalate(0)  # none sought: nothing to widen
