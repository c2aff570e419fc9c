"""Compiled loops of ``render.py`` (numba, ``jit.compiled``): the projection of the cloud
and the two-pass z-buffer, in which every projected point covers the s x s pixels nearest
to it.

Pixel (column, row) centres at integers; buffers are flat, index row * width + column.
The arithmetic is float32, operation for operation as numpy evaluates the same expressions
on float32 arrays (no fused multiply-add), and the result does not depend on how the points
are ordered or chunked: each z-buffer pass keeps a minimum per pixel.
"""

from __future__ import annotations

import numpy as np

from .jit import compiled


@compiled()
def project_points(xyz, centre, R, K, dist, limits, near, index, u, v, z):
    """Project the world points xyz (M, 3) float64 (m) by the camera at ``centre`` (3,)
    float64 with rotation R (3, 3) float32 (world -> camera rows), intrinsics K (3, 3)
    float32 and distortion ``dist`` (5,) float32 (k1, k2, p1, p2, k3; all 0: none). Kept:
    depth along the optical axis > ``near`` and undistorted normalised coordinates within
    ``limits`` (5,) float32 (xmin, xmax, ymin, ymax, r^2 max; inf: no radius test). Writes
    the kept points' index into xyz, distorted pixel coordinates u, v and depth z (float32,
    each (M,)) from position 0 -> their number. The shift to the centre is float64, cast to
    float32 per coordinate."""
    xmin, xmax, ymin, ymax, r2max = limits[0], limits[1], limits[2], limits[3], limits[4]
    distorted = False
    for c in range(5):
        if dist[c] != 0:
            distorted = True
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    one = np.float32(1.0)
    two = np.float32(2.0)
    n = 0
    for i in range(xyz.shape[0]):
        d0 = np.float32(xyz[i, 0] - centre[0])
        d1 = np.float32(xyz[i, 1] - centre[1])
        d2 = np.float32(xyz[i, 2] - centre[2])
        zi = R[2, 0] * d0 + R[2, 1] * d1 + R[2, 2] * d2
        if not zi > near:
            continue
        inv = one / zi
        xn = (R[0, 0] * d0 + R[0, 1] * d1 + R[0, 2] * d2) * inv
        yn = (R[1, 0] * d0 + R[1, 1] * d1 + R[1, 2] * d2) * inv
        if not (xn >= xmin and xn <= xmax and yn >= ymin and yn <= ymax):
            continue
        if r2max < np.inf and not xn * xn + yn * yn <= r2max:
            continue
        if distorted:
            r2 = xn * xn + yn * yn
            radial = one + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = xn * radial + two * p1 * xn * yn + p2 * (r2 + two * xn * xn)
            yd = yn * radial + p1 * (r2 + two * yn * yn) + two * p2 * xn * yn
        else:
            xd, yd = xn, yn
        index[n] = i
        u[n] = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
        v[n] = K[1, 1] * yd + K[1, 2]
        z[n] = zi
        n += 1
    return n


@compiled()
def nearest_depths(u, v, z, size, width, height, zfront):
    """Pass 1: ``zfront`` (height * width,) float32 (inf: empty) lowered to the smallest
    depth z (n,) float32 m of the points (u, v) (n,) float32 px whose size (n,) int8 x size
    footprint covers the pixel."""
    for i in range(u.shape[0]):
        s = size[i]
        half = np.float32((s - 1) / 2.0 - 0.5)
        u0 = int(np.floor(u[i] - half))
        v0 = int(np.floor(v[i] - half))
        zi = z[i]
        for dy in range(s):
            row = v0 + dy
            if row < 0 or row >= height:
                continue
            for dx in range(s):
                col = u0 + dx
                if col < 0 or col >= width:
                    continue
                k = row * width + col
                if zi < zfront[k]:
                    zfront[k] = zi


@compiled()
def nearest_centres(u, v, z, size, index, width, height, zfront, tol, keys):
    """Pass 2: of the points within the relative ``tol`` (float32, 1 + surface_tol) of a
    pixel's front depth ``zfront``, the one projecting closest to the pixel centre wins:
    ``keys`` (height * width,) int64 (int64 max: empty) lowered to (squared distance in
    1/1024 px^2, at most 65535) << 32 | cloud ``index`` (n,) int64."""
    scale = np.float32(1024.0)
    cap = np.float32(65535.0)
    for i in range(u.shape[0]):
        s = size[i]
        half = np.float32((s - 1) / 2.0 - 0.5)
        ui, vi, zi = u[i], v[i], z[i]
        u0 = int(np.floor(ui - half))
        v0 = int(np.floor(vi - half))
        for dy in range(s):
            row = v0 + dy
            if row < 0 or row >= height:
                continue
            dv = vi - np.float32(row)
            dv2 = dv * dv
            for dx in range(s):
                col = u0 + dx
                if col < 0 or col >= width:
                    continue
                k = row * width + col
                if not zi <= zfront[k] * tol:
                    continue
                du = ui - np.float32(col)
                d2 = du * du + dv2
                key = (np.int64(min(d2 * scale, cap)) << 32) | index[i]
                if key < keys[k]:
                    keys[k] = key


@compiled()
def kept_depths(keys, xyz, centre, axis, empty, zw):
    """zw (P,) float32: the depth along the optical ``axis`` (3,) float64 (R's third row)
    of each pixel's winning point (the low 32 bits of its key in ``keys`` (P,) int64; xyz
    (N, 3) float64 world, m; ``centre`` the camera's); pixels whose key is ``empty`` are left
    as they are."""
    for k in range(keys.shape[0]):
        key = keys[k]
        if key == empty:
            continue
        g = key & 0xFFFFFFFF
        d0 = xyz[g, 0] - centre[0]
        d1 = xyz[g, 1] - centre[1]
        d2 = xyz[g, 2] - centre[2]
        zw[k] = np.float32(d0 * axis[0] + d1 * axis[1] + d2 * axis[2])


@compiled()
def fill_maps(keys, zw, limit, xyz, rgb, centre, empty, valid, index, image, xyz_map, range_map):
    """The rendering's maps at the pixels whose winning point (``keys`` (P,) int64, not
    ``empty``) is kept, i.e. whose depth ``zw`` (P,) float32 <= ``limit`` (P,) float32 (the
    occlusion test): valid (P,) True, index (P,) its cloud index, image (P, 3) its colour
    (``rgb`` (N, 3) uint8), xyz_map (P, 3) its coordinates (``xyz`` (N, 3) float64) and
    range_map (P,) float32 its distance to ``centre`` (m). Other pixels are left as they are."""
    for k in range(keys.shape[0]):
        key = keys[k]
        if key == empty or not zw[k] <= limit[k]:
            continue
        g = key & 0xFFFFFFFF
        valid[k] = True
        index[k] = g
        for c in range(3):
            image[k, c] = rgb[g, c]
            xyz_map[k, c] = xyz[g, c]
        d0 = xyz[g, 0] - centre[0]
        d1 = xyz[g, 1] - centre[1]
        d2 = xyz[g, 2] - centre[2]
        range_map[k] = np.float32(np.sqrt(d0 * d0 + d1 * d1 + d2 * d2))
