"""Residual motion of the stable ground, per frame, from stable-area tracks.

After stabilisation (``stabilize.py``) the stable ground still moves a little in the image:
the homography was fitted on the features of one frame pair, which a hazy frame or a
shadowed slope leaves few and clustered, so it extrapolates poorly. The tracks of the
stable points (grid points in the stable zone and the extra stable queries) measure that
residual motion where they are; its model is removed from every track of the frame:

- ``"shift"``: the paper's correction, the median displacement of the stable tracks;
- ``"affine"`` / ``"homography"``: a least-squares fit of the stable tracks' positions in
  the frame to theirs in the batch's first frame, on the tracks a robust (least median of
  squares) affine fit keeps;
- ``"auto"`` (default): per frame, the model that best predicts stable tracks it was not
  fitted to (spatial cross-validation over blocks of the stable area); a richer model must
  score :data:`.camera_fit.MODEL_MARGIN` better than the simpler one, so noise alone keeps
  the shift, and the homography is tried only where the stable tracks surround the moving ground's
  tracks (:data:`MIN_ENCLOSED`).

Pixels are (x, y) reference-frame px (stabilised), origin at the centre of the top-left
pixel. A correction ``C`` (3, 3) maps a frame's stabilised px to corrected px.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .camera_fit import beats_simpler, spatial_folds
from .errors import InputError
from .stabilize import apply_homography

#: the residual-motion models, simplest first ("auto" chooses among them per frame)
MODELS = ("shift", "affine", "homography")
MODEL_CHOICES = (*MODELS, "auto")
#: fewest valid stable tracks a model is fitted to (fewer: the simpler model)
MIN_POINTS = {"shift": 5, "affine": 12, "homography": 24}
#: spatial cross-validation folds over the stable area (cells of a 4 x 4 grid)
FOLDS = 5
#: "auto" tries the homography only where at least this share of the frame's target tracks
#: (the moving ground's) lie inside the stable tracks' convex hull: the correction
#: interpolates there (the held-out score cannot tell how a model extrapolates beyond the
#: stable area, and a projective one extrapolates worst)
MIN_ENCLOSED = 0.8
#: stable tracks farther than this many robust sigmas (at least ``OUTLIER_PX`` px) from a
#: robust affine fit are left out (tracks that moved, mismatches)
INLIER_SIGMAS = 3.0
OUTLIER_PX = 0.5


@dataclass(frozen=True)
class StableMotion:
    """Per-frame residual motion of a batch.

    corrections: (S, 3, 3) maps of frame s's stabilised px to corrected px (identity for
    frame 0 and frames without enough stable tracks); models: (S,) the model used per frame
    ("" where none); n_points: (S,) stable tracks it was fitted to."""

    corrections: np.ndarray
    models: tuple
    n_points: np.ndarray

    def apply(self, xy: np.ndarray) -> np.ndarray:
        """Corrected positions (S, N, 2) of tracks ``xy`` (S, N, 2) px."""
        out = np.empty_like(np.asarray(xy, float))
        for s in range(len(xy)):
            out[s] = apply_homography(self.corrections[s], xy[s])
        return out


def _affine_lstsq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-squares affine (3, 3) map of a (n, 2) -> b (n, 2), in centred coordinates."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    X = np.column_stack([a - ca, np.ones(len(a))])
    coef, *_ = np.linalg.lstsq(X, b - cb, rcond=None)  # (3, 2)
    M = np.eye(3)
    M[:2, :2] = coef[:2].T
    M[:2, 2] = cb + coef[2] - coef[:2].T @ ca
    return M


def _lstsq(model: str, a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """Least-squares (3, 3) map of ``model`` taking a (n, 2) to b (n, 2) (the shift: the
    median displacement), or None when it is degenerate."""
    if model == "shift":
        M = np.eye(3)
        M[:2, 2] = np.median(b - a, axis=0)
        return M
    if model == "affine":
        M = _affine_lstsq(a, b)
    else:
        M, _ = cv2.findHomography(a, b, 0)  # normalised DLT
        if M is None or not np.isfinite(M).all() or abs(M[2, 2]) < 1e-12:
            return None
        M = M / M[2, 2]
    if not np.isfinite(M).all() or np.linalg.det(M[:2, :2]) <= 0:
        return None
    return M


def inliers(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n,) bool: the stable tracks a (n, 2) -> b (n, 2) that follow the frame's residual
    motion: within :data:`INLIER_SIGMAS` robust sigmas (at least :data:`OUTLIER_PX`) of a
    least-median-of-squares affine fit (of the median shift when too few for one)."""
    M = None
    if len(a) >= MIN_POINTS["affine"]:
        A, _ = cv2.estimateAffine2D(a, b, method=cv2.LMEDS)
        M = None if A is None or not np.isfinite(A).all() else np.vstack([A, [0.0, 0.0, 1.0]])
    if M is None:
        M = _lstsq("shift", a, b)
    r = np.linalg.norm(apply_homography(M, a) - b, axis=1)
    return r <= max(INLIER_SIGMAS * 1.4826 * float(np.median(r)), OUTLIER_PX)


def enclosed_share(hull_of: np.ndarray, points: np.ndarray) -> float:
    """Share of ``points`` (m, 2) inside the convex hull of ``hull_of`` (n, 2); 1 when there
    are no points, 0 when the hull is degenerate (fewer than 3 points, collinear)."""
    if len(points) == 0:
        return 1.0
    from scipy.spatial import Delaunay, QhullError

    try:
        tri = Delaunay(hull_of)
    except (QhullError, ValueError):
        return 0.0
    return float(np.mean(tri.find_simplex(points) >= 0))


def _folds(a: np.ndarray, k: int = FOLDS) -> np.ndarray:
    """Fold index (n,) of points a (n, 2): the registration's spatial folds
    (:func:`camera_fit.spatial_folds`, a 4 x 4 grid of cells) over their bounding box."""
    lo = a.min(axis=0)
    span = np.maximum(a.max(axis=0) - lo, 1e-9)
    return spatial_folds(a - lo, span[0], span[1], k)


def heldout_score(model: str, a: np.ndarray, b: np.ndarray, k: int = FOLDS) -> float:
    """Median held-out residual (px) of ``model`` mapping a (n, 2) -> b (n, 2) (outliers
    removed): each fold of :func:`_folds` predicted by the least-squares model of the
    others; inf when a fold cannot be fitted."""
    fold = _folds(a, k)
    res = np.full(len(a), np.nan)
    for f in range(k):
        test = fold == f
        if not test.any():
            continue
        train = ~test
        if train.sum() < MIN_POINTS[model]:
            return np.inf
        M = _lstsq(model, a[train], b[train])
        if M is None:
            return np.inf
        res[test] = np.linalg.norm(apply_homography(M, a[test]) - b[test], axis=1)
    res = res[np.isfinite(res)]
    return float(np.median(res)) if res.size else np.inf


def choose_model(a: np.ndarray, b: np.ndarray, models=MODELS) -> str:
    """The model of ``models`` (simplest first, "shift" first) for stable positions
    a (n, 2) -> b (n, 2) (outliers removed): the richest one whose held-out score beats the
    simpler choice by :data:`.camera_fit.MODEL_MARGIN`."""
    best, best_score = "shift", heldout_score("shift", a, b)
    for model in models[1:]:
        if len(a) < MIN_POINTS[model]:
            break
        score = heldout_score(model, a, b)
        if beats_simpler(score, best_score):
            best, best_score = model, score
    return best


def fit_stable_motion(
    tracks_xy: np.ndarray,
    stable: np.ndarray,
    model: str = "auto",
    targets: np.ndarray | None = None,
) -> StableMotion:
    """Residual motion per frame of the ``stable`` (N,) bool tracks of ``tracks_xy``
    (S, N, 2) stabilised px, relative to frame 0, as a :class:`StableMotion`. ``model``: one
    of :data:`MODEL_CHOICES`; a frame with too few valid stable tracks for it gets the
    richest model they allow (none below :data:`MIN_POINTS` ``["shift"]``). ``targets``
    (N,) bool: the tracks whose correction matters most (the moving ground; default: the
    tracks that are not stable), which "auto" wants surrounded by stable tracks."""
    xy = np.asarray(tracks_xy, dtype=np.float64)
    stable = np.asarray(stable, dtype=bool)
    if xy.ndim != 3 or xy.shape[2] != 2 or stable.shape != (xy.shape[1],):
        raise InputError(
            f"expected tracks (S, N, 2) and stable (N,), got {xy.shape} and {stable.shape}",
            key="stable",
        )
    if model not in MODEL_CHOICES:
        raise InputError(
            f"residual-motion model {model!r}: expected one of {', '.join(MODEL_CHOICES)}",
            key="tracking.shift_model",
        )
    S = xy.shape[0]
    corr = np.repeat(np.eye(3)[None], S, axis=0)
    models = [""] * S
    counts = np.zeros(S, dtype=int)
    ref = xy[0, stable]
    targets = ~stable if targets is None else np.asarray(targets, dtype=bool) & ~stable
    others = xy[:, targets]
    for s in range(1, S):
        cur = xy[s, stable]
        ok = np.isfinite(cur).all(axis=1) & np.isfinite(ref).all(axis=1)
        a, b = cur[ok], ref[ok]
        counts[s] = len(a)
        if len(a) < MIN_POINTS["shift"]:
            continue
        keep = inliers(a, b)
        a_in, b_in = a[keep], b[keep]
        m = model
        if model == "auto":
            moving_now = others[s][np.isfinite(others[s]).all(axis=1)]
            surrounded = enclosed_share(a_in, moving_now) >= MIN_ENCLOSED
            m = choose_model(a_in, b_in, MODELS if surrounded else MODELS[:2])
        while MIN_POINTS[m] > len(a_in) and m != "shift":
            m = MODELS[MODELS.index(m) - 1]
        # the shift is the paper's median over all stable tracks; the others fit the inliers
        M = _lstsq(m, a, b) if m == "shift" else _lstsq(m, a_in, b_in)
        if M is None:  # a degenerate richer fit: the shift always exists
            m, M = "shift", _lstsq("shift", a, b)
        corr[s], models[s] = M, m
    return StableMotion(corr, tuple(models), counts)
