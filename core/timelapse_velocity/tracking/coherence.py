"""Neighbour coherence: does a point move like the points around it?

A doubtful LK result (fair NCC: snow dusting, shadows) is accepted when its step agrees with
the median step of its nearest accepted neighbours - ground moves coherently, a wrong match
does not. Neighbourhoods are fixed per batch (nearest queries in frame 0); steps are (x, y) px.
"""
from __future__ import annotations

import numpy as np

from ..jit import compiled


def neighbours(q: np.ndarray, k: int, radius_px: float) -> np.ndarray:
    """(N, k') int indices of each of the points q (N, 2) px's nearest other points within
    radius_px, nearest first (k' = min(k, N - 1), at least 1); N where there are fewer."""
    from scipy.spatial import cKDTree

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


@compiled()
def _median(v, count):
    """Median of the finite values among v[:count] (NaN when there are none)."""
    m = 0
    for j in range(count):
        if np.isfinite(v[j]):
            v[m] = v[j]
            m += 1
    if m == 0:
        return np.nan
    s = np.sort(v[:m])
    if m % 2:
        return s[m // 2]
    return 0.5 * (s[m // 2 - 1] + s[m // 2])


@compiled()
def median_step(nbr, idx, ref, step, k):
    """Median step (m, 2) px (each axis on its own) of the k nearest ``ref`` points (bool
    (N,)) among the neighbours nbr (N, k') of each point idx (m,); NaN where fewer than 3
    of them are ``ref``. step: (N, 2) px."""
    n = ref.shape[0]
    out = np.full((idx.shape[0], 2), np.nan)
    vx = np.empty(nbr.shape[1])
    vy = np.empty(nbr.shape[1])
    for i in range(idx.shape[0]):
        row = nbr[idx[i]]
        c = 0
        for j in range(row.shape[0]):
            p = row[j]
            if p < n and ref[p]:
                vx[c] = step[p, 0]
                vy[c] = step[p, 1]
                c += 1
                if c == k:
                    break
        if c >= 3:
            out[i, 0] = _median(vx, c)
            out[i, 1] = _median(vy, c)
    return out


def coherent(nbr: np.ndarray, doubt: np.ndarray, ref: np.ndarray, step: np.ndarray, *, k: int,
             tolerance_px: float) -> np.ndarray:
    """(m,) bool: points doubt (m,) whose step (step (N, 2) px) is within tolerance_px + 1/4
    of the neighbours' median step (strain: a relative part) of :func:`median_step`."""
    doubt = np.ascontiguousarray(doubt, np.int64)
    med = median_step(nbr, doubt, np.ascontiguousarray(ref, np.bool_),
                      np.ascontiguousarray(step, np.float64), k)
    dev = np.linalg.norm(step[doubt] - med, axis=1)
    limit = tolerance_px + 0.25 * np.linalg.norm(med, axis=1)
    return np.isfinite(dev) & (dev <= limit)
