"""Compiled loop of :mod:`~timelapse_velocity.tracking.strain` (numba, ``jit.compiled``).

Pixels (x, y) float64, neighbour indices int64 (N: none).
"""

from __future__ import annotations

import numpy as np

from ..jit import compiled


@compiled()
def local_affine(q, p, nbr, have, idx, k, min_spread_px):
    """Least-squares J (m, 2, 2) with p_j ~ c + J q_j over point idx[i] itself (when it
    ``have``s a position) and its k nearest neighbours (in the order of nbr's row) that have
    one; ok (m,) bool: at least 4 such points whose frame-0 positions spread by at least
    min_spread_px RMS along their smaller principal axis (J = identity where not ok)."""
    n = q.shape[0]
    m = idx.shape[0]
    J = np.zeros((m, 2, 2))
    ok = np.zeros(m, np.bool_)
    rows = np.empty(k + 1, np.int64)
    for a in range(m):
        J[a, 0, 0] = 1.0
        J[a, 1, 1] = 1.0
        i = idx[a]
        c = 0
        if have[i]:
            rows[0] = i
            c = 1
        used = 0
        for j in nbr[i]:
            if used == k:
                break
            if j < n and have[j]:
                rows[c] = j
                c += 1
                used += 1
        if c < 4:
            continue
        qx = 0.0
        qy = 0.0
        px = 0.0
        py = 0.0
        for b in range(c):
            qx += q[rows[b], 0]
            qy += q[rows[b], 1]
            px += p[rows[b], 0]
            py += p[rows[b], 1]
        qx /= c
        qy /= c
        px /= c
        py /= c
        sxx = 0.0
        sxy = 0.0
        syy = 0.0
        u00 = 0.0  # sum dp_x dq_x
        u01 = 0.0  # sum dp_x dq_y
        u10 = 0.0
        u11 = 0.0
        for b in range(c):
            dx = q[rows[b], 0] - qx
            dy = q[rows[b], 1] - qy
            ex = p[rows[b], 0] - px
            ey = p[rows[b], 1] - py
            sxx += dx * dx
            sxy += dx * dy
            syy += dy * dy
            u00 += ex * dx
            u01 += ex * dy
            u10 += ey * dx
            u11 += ey * dy
        # the smaller eigenvalue of the frame-0 positions' scatter, per point
        small = 0.5 * (sxx + syy - np.sqrt((sxx - syy) ** 2 + 4.0 * sxy * sxy)) / c
        det = sxx * syy - sxy * sxy
        if not (small >= min_spread_px * min_spread_px) or det <= 0.0:
            continue
        j00 = (u00 * syy - u01 * sxy) / det
        j01 = (u01 * sxx - u00 * sxy) / det
        j10 = (u10 * syy - u11 * sxy) / det
        j11 = (u11 * sxx - u10 * sxy) / det
        if not (np.isfinite(j00) and np.isfinite(j01) and np.isfinite(j10) and np.isfinite(j11)):
            continue
        J[a, 0, 0] = j00
        J[a, 0, 1] = j01
        J[a, 1, 0] = j10
        J[a, 1, 1] = j11
        ok[a] = True
    return J, ok
