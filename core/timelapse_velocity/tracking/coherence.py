"""Neighbour coherence: does a point move like the points around it?

A doubtful LK result (fair NCC: snow dusting, shadows) is accepted when its step agrees with
the median step of its nearest accepted neighbours - ground moves coherently, a wrong match
does not. Neighbourhoods are fixed per batch (nearest queries in frame 0); steps are (x, y) px.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ._kernels_coherence import median_step

__all__ = ["coherent", "median_step", "neighbours"]


def neighbours(q: np.ndarray, k: int, radius_px: float) -> np.ndarray:
    """(N, k') int indices of each of the points q (N, 2) px's nearest other points within
    radius_px, nearest first (k' = min(k, N - 1), at least 1); N where there are fewer."""
    n = len(q)
    k = min(k, n - 1)
    if k < 1:
        return np.full((n, 1), n)
    finite = np.where(np.isfinite(q), q, -1e9)
    _, nb = cKDTree(finite).query(finite, k=k + 1, distance_upper_bound=radius_px)
    nb = nb.reshape(n, k + 1)
    # drop each point itself (normally the first column; duplicates may swap it)
    own = nb == np.arange(n)[:, None]
    order = np.argsort(own, axis=1, kind="stable")
    return np.take_along_axis(np.where(own, n, nb), order, axis=1)[:, :k]


def coherent(
    nbr: np.ndarray,
    doubt: np.ndarray,
    ref: np.ndarray,
    step: np.ndarray,
    *,
    k: int,
    tolerance_px: float,
) -> np.ndarray:
    """(m,) bool: points doubt (m,) whose step (step (N, 2) px) is within tolerance_px + 1/4
    of the neighbours' median step (strain: a relative part) of :func:`median_step`."""
    doubt = np.ascontiguousarray(doubt, np.int64)
    med = median_step(
        nbr, doubt, np.ascontiguousarray(ref, np.bool_), np.ascontiguousarray(step, np.float64), k
    )
    dev = np.linalg.norm(step[doubt] - med, axis=1)
    limit = tolerance_px + 0.25 * np.linalg.norm(med, axis=1)
    return np.isfinite(dev) & (dev <= limit)
