"""Compiled loops of :mod:`~timelapse_velocity.tracking.lucas_kanade` (numba, ``jit.compiled``).

Images (H, W) uint8, windows float32 rows padded to :func:`stride_of`, pixels (x, y)
float64 of the level sampled.
"""

from __future__ import annotations

import numpy as np

from ..jit import compiled


@compiled()
def stride_of(size):
    """Row length (px) of the kernels' padded windows: size rounded up to a multiple of 8,
    so that the inner loops run in whole 8-float SIMD vectors."""
    return (size + 7) // 8 * 8


@compiled(fast=True)
def _window(img, x, y, half, out, stride):
    """Sample the window of img centred on (x, y) into out (flat, float32): 2 half + 1 rows
    of ``stride`` >= 2 half + 1 samples each, from column x - half on (samples beyond the
    window are whatever lies to its right); bilinear, border replicated."""
    h, w = img.shape
    fx0 = np.floor(x)
    fy0 = np.floor(y)
    ax = np.float32(x - fx0)
    ay = np.float32(y - fy0)
    w00 = (np.float32(1.0) - ax) * (np.float32(1.0) - ay)
    w01 = ax * (np.float32(1.0) - ay)
    w10 = (np.float32(1.0) - ax) * ay
    w11 = ax * ay
    x0 = int(fx0) - half
    y0 = int(fy0) - half
    size = 2 * half + 1
    if x0 >= 0 and y0 >= 0 and x0 + stride < w and y0 + size < h:
        for r in range(size):
            ra = img[y0 + r, x0 : x0 + stride + 1]
            rb = img[y0 + r + 1, x0 : x0 + stride + 1]
            o = out[r * stride : (r + 1) * stride]
            for c in range(stride):
                o[c] = (
                    w00 * np.float32(ra[c])
                    + w01 * np.float32(ra[c + 1])
                    + w10 * np.float32(rb[c])
                    + w11 * np.float32(rb[c + 1])
                )
    else:
        k = 0
        for r in range(size):
            ya = min(max(y0 + r, 0), h - 1)
            yb = min(max(y0 + r + 1, 0), h - 1)
            for c in range(stride):
                xa = min(max(x0 + c, 0), w - 1)
                xb = min(max(x0 + c + 1, 0), w - 1)
                out[k] = (
                    w00 * np.float32(img[ya, xa])
                    + w01 * np.float32(img[ya, xb])
                    + w10 * np.float32(img[yb, xa])
                    + w11 * np.float32(img[yb, xb])
                )
                k += 1


@compiled(fast=True)
def _warped_window(img, x, y, jinv, half, out, stride):
    """Like :func:`_window`, but sample img at (x, y) + jinv (2, 2) @ (c - half, r - half)
    for row r, column c of out (a window that deforms with the ground's local affine motion;
    jinv maps window offsets of the target frame to offsets of img); bilinear, border
    replicated."""
    h, w = img.shape
    size = 2 * half + 1
    j00, j01, j10, j11 = jinv[0, 0], jinv[0, 1], jinv[1, 0], jinv[1, 1]
    for r in range(size):
        dy = r - half
        for c in range(stride):
            dx = c - half
            sx = x + j00 * dx + j01 * dy
            sy = y + j10 * dx + j11 * dy
            fx0 = np.floor(sx)
            fy0 = np.floor(sy)
            ax = np.float32(sx - fx0)
            ay = np.float32(sy - fy0)
            xa = min(max(int(fx0), 0), w - 1)
            xb = min(max(int(fx0) + 1, 0), w - 1)
            ya = min(max(int(fy0), 0), h - 1)
            yb = min(max(int(fy0) + 1, 0), h - 1)
            out[r * stride + c] = (
                (np.float32(1.0) - ax) * (np.float32(1.0) - ay) * np.float32(img[ya, xa])
                + ax * (np.float32(1.0) - ay) * np.float32(img[ya, xb])
                + (np.float32(1.0) - ax) * ay * np.float32(img[yb, xa])
                + ax * ay * np.float32(img[yb, xb])
            )


@compiled(fast=True)
def sample_windows(img, pts, jinv, half, min_eig, warped):
    """Windows of the first image at pts (n, 2) px of this level -> (T, DX, DY) each
    (n, (2 half + 1) * stride) float32, rows padded with zeros to :func:`stride_of`
    (intensity, gradient per px: Scharr / 32 of the interpolated window, which equals the
    interpolated Scharr image), the normal matrices A (n, 3) float64 [sum DX^2, sum DX DY,
    sum DY^2] and ok (n,) bool (finite, inside the image, minimum eigenvalue >= min_eig per
    window pixel). Rows of points outside the image may hold anything. ``warped``: point
    i's window samples img at pts[i] + jinv[i] @ offset (jinv (n, 2, 2), the inverse of the
    local affine motion from the first image to the target frame: a window that looks like
    the target frame's undeformed one, gradients per target-frame px); otherwise the square
    window (jinv unused, any (k, 2, 2) array). Called from Python only: compiled inside
    another kernel, its float32 sums come out in another order than when cached."""
    n = pts.shape[0]
    h, w = img.shape
    size = 2 * half + 1
    m = size * size
    stride = stride_of(size)
    big = size + 2  # rows of the sampled window
    wide = stride + 2  # ... and columns (whole vectors below)
    buf = np.empty((big, wide), np.float32)
    flat = buf.reshape(big * wide)
    hd = np.empty((big, stride), np.float32)  # horizontal difference [-1 0 1]
    hs = np.empty((big, stride), np.float32)  # horizontal smoothing [3 10 3] / 32
    inside = np.zeros(stride, np.float32)  # 1 on the window's columns, 0 on the padding
    inside[:size] = 1.0
    T = np.empty((n, size * stride), np.float32)
    DX = np.empty((n, size * stride), np.float32)
    DY = np.empty((n, size * stride), np.float32)
    A = np.zeros((n, 3))
    ok = np.zeros(n, np.bool_)
    c3 = np.float32(3.0 / 32.0)
    c10 = np.float32(10.0 / 32.0)
    for i in range(n):
        x = pts[i, 0]
        y = pts[i, 1]
        if not (np.isfinite(x) and np.isfinite(y)) or x < 0 or y < 0 or x > w - 1 or y > h - 1:
            continue
        if warped:
            _warped_window(img, x, y, jinv[i], half + 1, flat, wide)
        else:
            _window(img, x, y, half + 1, flat, wide)
        # Scharr, separable: d/dx = [3 10 3]^T (x) [-1 0 1], d/dy = [-1 0 1]^T (x) [3 10 3]
        for r in range(big):
            for c in range(stride):
                hd[r, c] = buf[r, c + 2] - buf[r, c]
                hs[r, c] = c3 * (buf[r, c] + buf[r, c + 2]) + c10 * buf[r, c + 1]
        ti = T[i]
        gx = DX[i]
        gy = DY[i]
        a11 = np.float32(0.0)
        a12 = np.float32(0.0)
        a22 = np.float32(0.0)
        for r in range(size):
            for c in range(stride):
                k = r * stride + c
                vx = (c3 * (hd[r, c] + hd[r + 2, c]) + c10 * hd[r + 1, c]) * inside[c]
                vy = (hs[r + 2, c] - hs[r, c]) * inside[c]
                ti[k] = buf[r + 1, c + 1] * inside[c]
                gx[k] = vx
                gy[k] = vy
                a11 += vx * vx
                a12 += vx * vy
                a22 += vy * vy
        A[i, 0] = a11
        A[i, 1] = a12
        A[i, 2] = a22
        e = (a11 + a22 - np.sqrt((a11 - a22) ** 2 + 4.0 * a12 * a12)) / (2.0 * m)
        ok[i] = e >= min_eig
    return T, DX, DY, A, ok


@compiled(fast=True)
def iterate(T, DX, DY, A, ok, idx, img, pts, half, iterations, eps, final, patch):
    """Gauss-Newton LK of templates idx (m,) (rows of T/DX/DY/A/ok) in img; pts (m, 2) px:
    start in, result out (updated in place). Returns status (m,) bool (False: template
    not usable or the point left the image; with ``final`` False a point outside only
    stops, as on the coarse levels of a pyramid). With ``final``, patch (m, (2 half + 1)^2)
    receives img's window at the result (unless it has no rows). T/DX/DY: padded rows of
    :func:`sample_templates`."""
    h, w = img.shape
    size = 2 * half + 1
    mlen = T.shape[1]
    stride = mlen // size
    buf = np.empty(mlen, np.float32)
    status = np.zeros(idx.shape[0], np.bool_)
    for j in range(idx.shape[0]):
        i = idx[j]
        if not ok[i]:
            continue
        a11 = A[i, 0]
        a12 = A[i, 1]
        a22 = A[i, 2]
        det = a11 * a22 - a12 * a12
        if det < 1.1920929e-07:
            continue
        x = pts[j, 0]
        y = pts[j, 1]
        ti = T[i]
        gxi = DX[i]
        gyi = DY[i]
        good = True
        px = 0.0
        py = 0.0
        for it in range(iterations):
            if not (x >= -half and y >= -half and x < w + half and y < h + half):
                good = False
                break
            _window(img, x, y, half, buf, stride)
            b1 = np.float32(0.0)
            b2 = np.float32(0.0)
            for k in range(mlen):
                d = buf[k] - ti[k]
                b1 += d * gxi[k]
                b2 += d * gyi[k]
            sx = (a12 * b2 - a22 * b1) / det
            sy = (a12 * b1 - a11 * b2) / det
            x += sx
            y += sy
            if sx * sx + sy * sy <= eps * eps:
                break
            if it > 0 and abs(sx + px) < 0.01 and abs(sy + py) < 0.01:
                x -= 0.5 * sx
                y -= 0.5 * sy
                break
            px = sx
            py = sy
        pts[j, 0] = x
        pts[j, 1] = y
        if final:
            good = good and x >= 0 and y >= 0 and x <= w - 1 and y <= h - 1
            if good and patch.shape[0] > 0:
                _window(img, x, y, half, patch[j], size)
        status[j] = good
    return status
