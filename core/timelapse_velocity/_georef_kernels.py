"""Compiled loops of :mod:`~timelapse_velocity.georeference` (numba, :func:`~.jit.compiled`).

Pixels (x, y) = (column, row) of the reference frame, maps and points in float64.
"""

from __future__ import annotations

import numpy as np

from .jit import compiled

_RIDGE_PX2 = 1e-6  # regularises the slope terms when neighbours hold the same point


@compiled()
def _interpolate_kernel(maps, H, W, x, y, f, R, C, tol, lim2):
    """Per query: the 2 x 2 pixels' points (maps rows: nx, ny, 1/z, ux, uy) on the reference
    surface (the nearest pixel centre's point, else the nearest surface) within sqrt(lim2)
    px of the query's ray give 1/z = a + b du + c dv by least squares (du, dv px from the
    query, centred; a ridge of _RIDGE_PX2 on b, c); the ray (bilinear in the pixel-centre rays) at
    depth 1/a, in world coordinates R^T cam + C. -> (pts (M, 3), support px (M,), ok)."""
    m = x.shape[0]
    pts = np.full((m, 3), np.nan)
    support = np.full(m, np.nan)
    ok = np.zeros(m, np.bool_)
    nx = np.empty(4)
    ny = np.empty(4)
    iz = np.empty(4)
    du = np.empty(4)
    dv = np.empty(4)
    use = np.zeros(4, np.bool_)
    for i in range(m):
        fx0 = np.floor(x[i])
        fy0 = np.floor(y[i])
        x0 = int(fx0)
        y0 = int(fy0)
        if not (x0 >= 0 and y0 >= 0 and x0 + 1 < W and y0 + 1 < H):
            continue
        fx = x[i] - fx0
        fy = y[i] - fy0
        base = y0 * W + x0
        qx = 0.0
        qy = 0.0
        front = np.nan
        for c in range(4):
            r = base + (c & 1) + (c >> 1) * W
            nx[c] = maps[r, 0]
            ny[c] = maps[r, 1]
            iz[c] = maps[r, 2]
            wgt = (fx if c & 1 else 1.0 - fx) * (fy if c >> 1 else 1.0 - fy)
            qx += maps[r, 3] * wgt
            qy += maps[r, 4] * wgt
            if not np.isnan(iz[c]) and (np.isnan(front) or iz[c] > front):
                front = iz[c]
        near = (1 if fx >= 0.5 else 0) + (2 if fy >= 0.5 else 0)
        iz_ref = iz[near] if np.isfinite(iz[near]) else front
        # used corners: 1/z = a + b du + c dv by least squares on the centred du, dv (the
        # corners often hold one and the same point where the cloud is sparser than the
        # pixels; uncentred normal equations then cancel catastrophically)
        s1 = 0.0
        su = 0.0
        sv = 0.0
        t0 = 0.0
        sup2 = 0.0
        for c in range(4):
            u = (nx[c] - qx) * f
            v = (ny[c] - qy) * f
            du[c] = u
            dv[c] = v
            use[c] = False
            if abs(iz[c] - iz_ref) <= tol * iz_ref and u * u + v * v <= lim2:
                use[c] = True
                s1 += 1.0
                su += u
                sv += v
                t0 += iz[c]
                sup2 = max(sup2, u * u + v * v)
        if s1 < 3:
            continue
        mu = su / s1
        mv = sv / s1
        mz = t0 / s1
        suu = _RIDGE_PX2
        svv = _RIDGE_PX2
        suv = 0.0
        t1 = 0.0
        t2 = 0.0
        for c in range(4):
            if use[c]:
                u = du[c] - mu
                v = dv[c] - mv
                z = iz[c] - mz
                suu += u * u
                svv += v * v
                suv += u * v
                t1 += u * z
                t2 += v * z
        det = suu * svv - suv * suv
        b_ = (t1 * svv - t2 * suv) / det
        c_ = (t2 * suu - t1 * suv) / det
        a = mz - b_ * mu - c_ * mv
        if not (a > 0 and np.isfinite(a)):
            continue
        depth = 1.0 / a
        cx = qx * depth
        cy = qy * depth
        for k in range(3):
            pts[i, k] = R[0, k] * cx + R[1, k] * cy + R[2, k] * depth + C[k]
        support[i] = np.sqrt(sup2)
        ok[i] = True
    return pts, support, ok


@compiled()
def _nearest_kernel(xyz_map, valid_map, x, y, radius):
    H, W = valid_map.shape
    m = x.shape[0]
    out = np.full((m, 3), np.nan)
    lim = (radius + 0.5) ** 2
    for i in range(m):
        xc = int(np.rint(x[i]))
        yc = int(np.rint(y[i]))
        best = np.inf
        bx = -1
        by = -1
        for dy in range(-radius, radius + 1):
            cy = yc + dy
            if cy < 0 or cy >= H:
                continue
            for dx in range(-radius, radius + 1):
                cx = xc + dx
                if cx < 0 or cx >= W or not valid_map[cy, cx]:
                    continue
                d2 = (cx - x[i]) ** 2 + (cy - y[i]) ** 2
                if d2 < best and d2 <= lim:
                    best = d2
                    bx = cx
                    by = cy
        if bx >= 0:
            for k in range(3):
                out[i, k] = xyz_map[by, bx, k]
    return out


@compiled()
def undistort_fixed_point(xd, yd, dist, iterations, x, y):
    """The fixed-point undistortion of ``georeference._undistort`` per point: distorted
    normalised xd, yd (M,) -> x, y (M,) after ``iterations`` steps of x = (x_d -
    tangential(x)) / radial(x) with ``dist`` (5,) = k1, k2, p1, p2, k3 (float64, the same
    operations in the same order as the numpy expression)."""
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    n = xd.shape[0]
    for i in range(n):
        x[i] = xd[i]
        y[i] = yd[i]
    for _ in range(iterations):  # points innermost: independent, so the loop vectorises
        for i in range(n):
            xi, yi = x[i], y[i]
            r2 = xi * xi + yi * yi
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xi = (xd[i] - (2 * p1 * xi * yi + p2 * (r2 + 2 * xi * xi))) / radial
            y[i] = (yd[i] - (p1 * (r2 + 2 * yi * yi) + 2 * p2 * xi * yi)) / radial
            x[i] = xi
