"""The rendering's interpolated surface (``render.py``): the triangle loop compiled (numba,
``jit.compiled``), the vertex weights in numpy.

Triangles of projected cloud points rasterised with perspective-correct barycentric weights:
pixel (x, y) = (column, row), centres at integers; depths along the optical axis (m).
"""

from __future__ import annotations

import numpy as np

from .jit import compiled


@compiled()
def rasterise_triangles(tri, u, v, z, depth, surface_tol, owner):
    """Draw the triangles tri (T, 3) int64 of the vertices (u, v) (n,) px at depths z (n,) m.

    A pixel centre inside triangle k takes its perspective-correct depth (1/z linear in the
    image) where that is in front of ``depth`` (H, W) float32 (inf: empty) or on the same
    surface (within the relative ``surface_tol``): ``depth`` gets that depth and ``owner``
    (H, W) int32 the triangle's index k (-1 stays where nothing is drawn). Returns the
    number of pixels drawn."""
    h, w = depth.shape
    drawn = 0
    for k in range(tri.shape[0]):
        a, b, c = tri[k, 0], tri[k, 1], tri[k, 2]
        ua, va, ub, vb, uc, vc = u[a], v[a], u[b], v[b], u[c], v[c]
        det = (vb - vc) * (ua - uc) + (uc - ub) * (va - vc)
        if abs(det) < 1e-12:
            continue
        x0 = max(int(np.ceil(min(ua, ub, uc))), 0)
        x1 = min(int(np.floor(max(ua, ub, uc))), w - 1)
        y0 = max(int(np.ceil(min(va, vb, vc))), 0)
        y1 = min(int(np.floor(max(va, vb, vc))), h - 1)
        for y in range(y0, y1 + 1):
            for x in range(x0, x1 + 1):
                la = ((vb - vc) * (x - uc) + (uc - ub) * (y - vc)) / det
                lb = ((vc - va) * (x - uc) + (ua - uc) * (y - vc)) / det
                lc = 1.0 - la - lb
                if la < -1e-9 or lb < -1e-9 or lc < -1e-9:
                    continue
                zp = 1.0 / (la / z[a] + lb / z[b] + lc / z[c])
                if depth[y, x] < zp * (1.0 - surface_tol):
                    continue  # something nearer is already there
                depth[y, x] = zp
                owner[y, x] = k
                drawn += 1
    return drawn


def barycentric_weights(tri, u, v, z, x, y):
    """Perspective-correct weights (m, 3) of the vertices of triangles tri (m, 3) at pixel
    centres (x, y) (m,) px: world points are linear in them (u, v, z as above)."""
    ua, ub, uc = u[tri[:, 0]], u[tri[:, 1]], u[tri[:, 2]]
    va, vb, vc = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    det = (vb - vc) * (ua - uc) + (uc - ub) * (va - vc)
    la = ((vb - vc) * (x - uc) + (uc - ub) * (y - vc)) / det
    lb = ((vc - va) * (x - uc) + (ua - uc) * (y - vc)) / det
    lam = np.column_stack([la, lb, 1.0 - la - lb]) / z[tri]
    return lam / lam.sum(axis=1, keepdims=True)
