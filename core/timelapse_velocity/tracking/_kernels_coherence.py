"""Compiled loops of :mod:`~timelapse_velocity.tracking.coherence` (numba, ``jit.compiled``).

Steps (x, y) px float64, neighbour indices int64 (N: none).
"""

from __future__ import annotations

import numpy as np

from ..jit import compiled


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
