"""Matches on ground nearer than every feature match: a near foreground, matched at a
reduced scale.

A camera fitted to far matches is extrapolated over ground much nearer than them: a centre
error e moves ground at range d by ~ f e / d px, and far matches hardly see e (they see it
only through their parallax). Near ground is rarely matched at full resolution: the point
cloud's points lie several pixels apart there, so the rendering shows coloured splats where
the photo shows fine texture. Reduced by a few times (area average), both images show the
same blurred ground, and normalised cross-correlation finds it; those matches, pixels
coarser than the far ones but at a tenth of their range, fix the camera's position along
the view. :func:`near_ground_matches` finds them; :class:`NearGround` decides once per
registration whether and below which range they are sought, and widens the search (a
stronger reduction) while few of them fit the camera.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from .matching import DenseMatchOptions, Matches, dense_matches_ncc
from .registration_quality import (
    NEAR_GROUND_WARN_SHARE,
    cloud_sample,
    match_depth,
    near_ground_range_m,
)

#: NCC grid of the reduced images: 17 px patches every 2 px, searched +-16 px, peak >= 0.5
#: (at scale 2: 34 px patches every 4 px of the photo, +-32 px: the far matches can leave
#: the near ground tens of px off)
NEAR_DENSE = DenseMatchOptions(step=2, half=8, radius=16, min_ncc=0.5)
#: a reduced pixel counts as near (or as rendered) when this share of its block is
BLOCK_SHARE = 0.8
#: near matches of which fewer became inliers were searched too close (the camera puts the
#: near ground farther off): the next iteration reduces twice as much, up to MAX_SCALE
MIN_INLIER_SHARE = 0.3
MAX_SCALE = 8


def near_ground_matches(
    image, rendering, near_range_m: float, *, mask=None, scale: int = 2, max_points=None
) -> Matches:
    """Matches of the real ``image`` with ``rendering`` on the rendered ground nearer than
    ``near_range_m`` (m), found on both images reduced ``scale`` times.

    image: (H, W, 3) uint8 RGB. rendering: :class:`~.render.Rendering` from the current
    camera (H, W). mask: (H, W) bool, where the photo may be matched, or None. A patch of
    the reduced rendering is taken on a grid over the near ground (``NEAR_DENSE``) and
    searched in the reduced photo around the same position. max_points: keep at most this
    many (the highest NCC), or all. Returns :class:`Matches` in full-resolution pixels, xy0
    in the photo (sub-pixel), xy1 in the rendering, score = peak NCC; empty when nothing is
    near."""
    valid = np.asarray(rendering.valid, bool)
    with np.errstate(invalid="ignore"):
        near = valid & (np.nan_to_num(rendering.range_m, nan=np.inf) < near_range_m)
    if not near.any() or scale < 1:
        return Matches(np.empty((0, 2)), np.empty((0, 2)), np.empty(0))
    drawn = valid if rendering.filled is None else valid | np.asarray(rendering.filled, bool)
    photo = _reduce(cv2.cvtColor(np.asarray(image), cv2.COLOR_RGB2GRAY), scale)
    synth = _reduce(cv2.cvtColor(np.asarray(rendering.image), cv2.COLOR_RGB2GRAY), scale)
    where = _reduce_mask(near, scale) & _reduce_mask(drawn, scale)
    m = dense_matches_ncc(
        synth,
        photo,
        mask0=where,
        mask1=None if mask is None else _reduce_mask(np.asarray(mask, bool), scale),
        options=NEAR_DENSE if max_points is None else replace(NEAR_DENSE, max_points=max_points),
    )
    # reduced pixel centres -> full-resolution pixel centres
    return Matches(_full(m.xy1, scale), _full(m.xy0, scale), m.score)


def _reduce(grey: np.ndarray, scale: int) -> np.ndarray:
    h, w = grey.shape[:2]
    return cv2.resize(grey, (w // scale, h // scale), interpolation=cv2.INTER_AREA)


def _reduce_mask(mask: np.ndarray, scale: int) -> np.ndarray:
    return _reduce(mask.astype(np.float32), scale) >= BLOCK_SHARE


def _full(xy: np.ndarray, scale: int) -> np.ndarray:
    return (np.asarray(xy, float) + 0.5) * scale - 0.5


@dataclass
class NearGround:
    """Whether a registration seeks near-ground matches, decided once, when the loop first
    converges: ``range_m`` (None until decided, 0.0 for no) is
    :func:`~.registration_quality.near_ground_range_m` of the converged camera when more
    than ``NEAR_GROUND_WARN_SHARE`` of the visible cloud lies nearer (the camera would be
    warned about); it is kept for every later iteration (the near matches, once found,
    would otherwise lower the threshold below themselves). ``scale``: the reduction they
    are sought at (the configured one, doubled by :meth:`escalate`). ``matches``: (start,
    stop) of the last iteration's near matches among its matches, or None."""

    range_m: float | None = None
    scale: int = 0
    matches: tuple[int, int] | None = None

    def decide(self, cam, rendering, x_in, scale: int, seed: int = 0) -> float:
        """Decide from ``cam``'s rendering and the inliers ``x_in`` (N, 3) it was fitted
        to, once -> the range (m) below which near matches are sought at reduction
        ``scale`` (0.0: none)."""
        if self.range_m is None:
            depth = match_depth(cam, x_in, cloud_sample(rendering, seed=seed))
            wanted = depth["nearer_ground_share"] > NEAR_GROUND_WARN_SHARE
            self.range_m = near_ground_range_m(cam, x_in) if wanted else 0.0
            self.scale = int(scale)
        return self.range_m

    def escalate(self, n_inliers: int) -> bool:
        """After an iteration whose near matches gave ``n_inliers`` inliers: double the
        reduction (a search twice as wide) when fewer than ``MIN_INLIER_SHARE`` of them
        did and ``MAX_SCALE`` allows -> whether it did."""
        if self.matches is None:
            return False
        n = self.matches[1] - self.matches[0]
        reached = n > 0 and n_inliers >= MIN_INLIER_SHARE * n
        if reached or 2 * self.scale > MAX_SCALE:
            return False
        self.scale *= 2
        return True
