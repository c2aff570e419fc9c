"""Pyramidal Lucas-Kanade on shared pyramids (numba kernels in ``_kernels_lucas_kanade``).

OpenCV's ``calcOpticalFlowPyrLK`` rebuilds both pyramids and the derivative images of the
first image at every call, and re-samples the first image's windows every time; its Python
binding refuses prebuilt pyramids. Here a frame's pyramid is built once (:class:`Pyramid`)
and the windows of the first image ("templates": intensities, derivatives and the 2x2
normal matrix, :func:`sample_templates`) can be sampled once per pyramid level and reused in
every frame of a batch (:class:`Templates`, :func:`iterate`) - frame 0's windows at the query
points do not change within a batch.

The algorithm follows OpenCV's (Bouguet's) formulation: window of (2 half + 1)^2 px, no
weighting, derivatives Scharr / 32 of the first image at the window positions (computed on
the bilinearly sampled window, which equals sampling the Scharr image), Gauss-Newton steps
until a step is shorter than ``eps`` px or ``iterations`` were made, a half step back when
two steps cancel; a point whose normal matrix has a minimum eigenvalue below ``min_eig``
(per window pixel) or that leaves the image fails. Pixels (x, y) = (column, row), origin at
the centre of the top-left pixel; level l of a pyramid has coordinates p / 2**l. Images are
(H, W) uint8, windows are sampled bilinearly with the border replicated.
"""

from __future__ import annotations

import cv2
import numpy as np

from ._kernels_lucas_kanade import iterate, sample_windows, stride_of

__all__ = [
    "MIN_EIG",
    "Pyramid",
    "Templates",
    "WarpedTemplates",
    "iterate",
    "sample_templates",
    "sample_warped_templates",
    "stride_of",
    "track",
    "track_opencv",
]

MIN_EIG = 1e-4  # OpenCV's default minEigThreshold (per window pixel, intensity^2/px^2)


_SQUARE = np.zeros((1, 2, 2))  # sample_windows' jinv for square windows (unused)


def sample_templates(img: np.ndarray, pts: np.ndarray, half: int, min_eig: float) -> tuple:
    """Square windows of img (H, W) uint8 at pts (n, 2) px -> (T, DX, DY, A, ok) of
    :func:`~._kernels_lucas_kanade.sample_windows`."""
    return sample_windows(img, pts, _SQUARE, half, min_eig, False)


def sample_warped_templates(
    img: np.ndarray, pts: np.ndarray, jinv: np.ndarray, half: int, min_eig: float
) -> tuple:
    """Deformed windows: point i's window samples img at pts[i] + jinv[i] @ offset (jinv
    (n, 2, 2)) -> (T, DX, DY, A, ok) of :func:`~._kernels_lucas_kanade.sample_windows`."""
    return sample_windows(img, pts, jinv, half, min_eig, True)


class Pyramid:
    """Gaussian pyramid (cv2.pyrDown) of one (H, W) uint8 image, built lazily as levels
    are asked for."""

    def __init__(self, image: np.ndarray):
        self.images = [np.ascontiguousarray(image)]

    def image(self, l: int) -> np.ndarray:
        """(H / 2**l, W / 2**l) uint8 level l."""
        while len(self.images) <= l:
            self.images.append(cv2.pyrDown(self.images[-1]))
        return self.images[l]


def track(
    pyr0: Pyramid,
    pyr1: Pyramid,
    p0: np.ndarray,
    guess: np.ndarray,
    *,
    half: int,
    max_level: int,
    iterations: int,
    eps: float,
    min_eig: float = MIN_EIG,
    patches: bool = True,
):
    """LK p0 (n, 2) px in pyr0 -> (p1 (n, 2) float64, status (n,) bool, patch (n, (2 half
    + 1)^2) float32 window of pyr1's level-0 image at p1, None without ``patches``), coarse
    to fine from guess (n, 2)."""
    tm = Templates(pyr0, p0, half, min_eig)
    return tm.track(
        np.arange(len(tm.pts)),
        pyr1,
        guess,
        max_level=max_level,
        iterations=iterations,
        eps=eps,
        patches=patches,
    )


def track_opencv(
    pyr0: Pyramid,
    pyr1: Pyramid,
    p0: np.ndarray,
    guess: np.ndarray,
    *,
    win: int,
    max_level: int,
    iterations: int,
    eps: float,
):
    """``cv2.calcOpticalFlowPyrLK`` of p0 (n, 2) px from guess (n, 2) px on the level-0
    images (OpenCV builds its own pyramids; win x win px window) -> (p1 (n, 2) float64,
    status (n,) bool, None): the ``lk_backend="opencv"`` counterpart of :func:`track`."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, eps)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(
        pyr0.image(0),
        pyr1.image(0),
        p0.astype(np.float32).reshape(-1, 1, 2),
        guess.astype(np.float32).reshape(-1, 1, 2),
        winSize=(win, win),
        maxLevel=max_level,
        criteria=crit,
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    return p1.reshape(-1, 2).astype(np.float64), st.reshape(-1).astype(bool), None


class Templates:
    """Windows of one image (a :class:`Pyramid`) at fixed points (N, 2) px of level 0,
    sampled on each pyramid level when first needed and then reused: :meth:`track` runs
    LK of any subset of them into another image."""

    def __init__(self, pyr: Pyramid, pts: np.ndarray, half: int, min_eig: float = MIN_EIG):
        self.pyr = pyr
        self.half = half
        self.min_eig = min_eig
        self.pts = np.ascontiguousarray(pts, np.float64).reshape(-1, 2)
        self.levels: dict[int, tuple] = {}

    def level(self, l: int) -> tuple:
        """(T, DX, DY, A, ok) of :func:`sample_templates` on level l (sampled once)."""
        if l not in self.levels:
            self.levels[l] = sample_templates(
                self.pyr.image(l), self.pts / 2.0**l, self.half, self.min_eig
            )
        return self.levels[l]

    @property
    def T(self) -> np.ndarray:
        """(N, (2 half + 1)^2) float32 level-0 windows (intensities)."""
        size = 2 * self.half + 1
        padded = self.level(0)[0].reshape(len(self.pts), size, stride_of(size))
        return np.ascontiguousarray(padded[:, :, :size]).reshape(len(self.pts), size * size)

    def track(
        self,
        idx: np.ndarray,
        pyr1: Pyramid,
        guess: np.ndarray,
        *,
        iterations: int,
        eps: float,
        max_level: int = 0,
        patches: bool = True,
        out: np.ndarray | None = None,
    ):
        """LK of points idx (m,) from their guesses (m, 2) px of level 0 in pyr1, coarse to
        fine over levels max_level..0 -> (p1 (m, 2), status (m,), patch (m, (2 half + 1)^2)
        float32 window of pyr1's level 0 at p1; None without ``patches``). ``out``: a
        C-contiguous float32 (m, (2 half + 1)^2) array to write the patches into (returned
        as ``patch``)."""
        idx = np.ascontiguousarray(idx, np.int64)
        cur = np.array(guess, np.float64).reshape(-1, 2) / 2.0**max_level
        if out is not None and patches:
            patch = out
        else:
            patch = np.zeros((len(idx) if patches else 0, (2 * self.half + 1) ** 2), np.float32)
        for l in range(max_level, -1, -1):
            T, DX, DY, A, ok = self.level(l)
            st = iterate(
                T, DX, DY, A, ok, idx, pyr1.image(l), cur, self.half, iterations, eps, l == 0, patch
            )
            if l > 0:
                cur *= 2.0  # (coarse levels only move points: status from level 0)
        return cur, st, patch if patches else None


class WarpedTemplates(Templates):
    """:class:`Templates` whose windows deform with the ground: point i's window samples
    the image at pts[i] + jinv[i] @ offset (jinv (N, 2, 2), the inverse of the local affine
    motion (2 x 2 Jacobian) from this image to the target frame; the same on every level),
    so that LK compares it with the target frame's square window."""

    def __init__(self, pyr: Pyramid, pts: np.ndarray, jinv: np.ndarray, half: int, **kw):
        super().__init__(pyr, pts, half, **kw)
        self.jinv = np.ascontiguousarray(jinv, np.float64).reshape(-1, 2, 2)

    def level(self, l: int) -> tuple:
        if l not in self.levels:
            self.levels[l] = sample_warped_templates(
                self.pyr.image(l), self.pts / 2.0**l, self.jinv, self.half, self.min_eig
            )
        return self.levels[l]
