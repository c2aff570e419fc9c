"""Local deformation of the ground in the image: the affine motion of each point's
neighbourhood, from its neighbours' tracked positions.

A square window from frame 0 matches a frame where the ground has stretched, sheared or
rotated (a moving body: strain and perspective change) less and less well, and LK with it
drifts from the material point (``docs/error-budget.md``). The neighbours' positions give the
local Jacobian J (2 x 2) of the mapping frame-0 px -> frame-t px; a frame-0 window sampled
through J^-1 (:class:`~.lucas_kanade.WarpedTemplates`) looks like the frame-t window again.
Fitted over several neighbours (a grid step or more apart), J is far steadier than an affine
LK on one window. Pixels (x, y) px; neighbour indices as :func:`~.coherence.neighbours`
gives them (N: none).
"""

from __future__ import annotations

import numpy as np

from ._kernels_strain import local_affine

__all__ = ["local_jacobians"]


def local_jacobians(
    q: np.ndarray,
    p: np.ndarray,
    nbr: np.ndarray,
    have: np.ndarray,
    idx: np.ndarray,
    *,
    k: int,
    min_spread_px: float = 4.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Affine motion around points idx (m,): least-squares J (m, 2, 2) with p_j ~ c + J q_j
    over the k nearest neighbours j of each (rows of nbr (N, k')) that have a position
    (``have`` (N,) bool; q (N, 2) frame-0 px, p (N, 2) their positions in the other frame),
    the point itself included when it has one -> (J, ok (m,) bool). Not ok (J = identity):
    fewer than 4 such points, or spread along one line (the smaller principal axis of their
    frame-0 positions below ``min_spread_px`` RMS)."""
    return local_affine(
        np.ascontiguousarray(q, np.float64),
        np.ascontiguousarray(p, np.float64),
        np.ascontiguousarray(nbr, np.int64),
        np.ascontiguousarray(have, np.bool_),
        np.ascontiguousarray(idx, np.int64).reshape(-1),
        int(k),
        float(min_spread_px),
    )
