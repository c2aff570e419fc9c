"""Compiled loops of :func:`~timelapse_velocity.matching.dense_matches_ncc` (numba,
``jit.compiled``): patches of image 0 searched by normalised cross-correlation in image 1.

Images (H, W) float32 grey; pixel (column x, row y) centres at integers. The NCC is OpenCV's
``TM_CCOEFF_NORMED`` (the template and the window each minus their mean; a flat window
scores 0), summed in float64; the sub-pixel windows are bilinear samples with the image's
border replicated, as ``cv2.getRectSubPix`` takes them.
"""

from __future__ import annotations

import numpy as np

from .jit import compiled


@compiled()
def _zero_mean_template(f0, x, y, half, tpl):
    """tpl (n, n) float64 = the (2 half + 1)^2 patch of f0 centred on (x, y) minus its mean
    -> (its standard deviation, its mean) (grey levels)."""
    n = 2 * half + 1
    s = 0.0
    for i in range(n):
        for j in range(n):
            s += f0[y - half + i, x - half + j]
    mean = s / (n * n)
    ss = 0.0
    for i in range(n):
        for j in range(n):
            d = f0[y - half + i, x - half + j] - mean
            tpl[i, j] = d
            ss += d * d
    return np.sqrt(ss / (n * n)), mean


@compiled()
def _ncc(num, sw, sww, npx, tnorm):
    """TM_CCOEFF_NORMED from the window's sums (sum, sum of squares over npx pixels), the
    template-weighted sum ``num`` and the template's norm, with OpenCV's guard for flat
    windows."""
    t = np.sqrt(max(sww - sw * sw / npx, 0.0)) * tnorm
    a = abs(num)
    if a < t:
        return num / t
    if a < t * 1.125:
        return 1.0 if num > 0 else -1.0
    return 0.0


@compiled(fast=True)
def _ncc_map(f1, cx, cy, radius, tpl, tnorm, offset, work, out):
    """out (2 radius + 1, 2 radius + 1): NCC of tpl (n, n) with the windows of f1 centred on
    (cx + dx, cy + dy), dx, dy in -radius..radius (row dy, column dx). ``work`` (3, m + 1,
    m + 1) float64 scratch, m = n + 2 radius: the search area's grey levels minus
    ``offset`` (the template's mean: the NCC does not change, the sums cancel less) and
    their summed-area tables, so that a window's sums cost four look-ups."""
    n = tpl.shape[0]
    k = 2 * radius + 1
    m = n + 2 * radius
    y0 = cy - radius - n // 2
    x0 = cx - radius - n // 2
    area, s1, s2 = work[0], work[1], work[2]
    for i in range(m + 1):
        s1[i, 0] = 0.0
        s2[i, 0] = 0.0
    for j in range(m + 1):
        s1[0, j] = 0.0
        s2[0, j] = 0.0
    for i in range(m):
        r1 = 0.0
        r2 = 0.0
        for j in range(m):
            w = np.float64(f1[y0 + i, x0 + j]) - offset
            area[i, j] = w
            r1 += w
            r2 += w * w
            s1[i + 1, j + 1] = s1[i, j + 1] + r1
            s2[i + 1, j + 1] = s2[i, j + 1] + r2
    npx = n * n
    num = np.empty(k)
    for a in range(k):
        for b in range(k):
            num[b] = 0.0
        for i in range(n):
            row = area[a + i]
            for j in range(n):
                t = tpl[i, j]
                for b in range(k):
                    num[b] += t * row[b + j]
        for b in range(k):
            sw = s1[a + n, b + n] - s1[a, b + n] - s1[a + n, b] + s1[a, b]
            sww = s2[a + n, b + n] - s2[a, b + n] - s2[a + n, b] + s2[a, b]
            out[a, b] = _ncc(num[b], sw, sww, npx, tnorm)


@compiled()
def _sample(f1, x, y):
    """f1 at (x, y) px, bilinear, the border replicated."""
    h, w = f1.shape
    x = min(max(x, 0.0), w - 1.0)
    y = min(max(y, 0.0), h - 1.0)
    x0 = min(int(np.floor(x)), w - 2) if w > 1 else 0
    y0 = min(int(np.floor(y)), h - 2) if h > 1 else 0
    ax = x - x0
    ay = y - y0
    x1 = min(x0 + 1, w - 1)
    y1 = min(y0 + 1, h - 1)
    top = (1.0 - ax) * f1[y0, x0] + ax * f1[y0, x1]
    bottom = (1.0 - ax) * f1[y1, x0] + ax * f1[y1, x1]
    return (1.0 - ay) * top + ay * bottom


@compiled()
def _ncc_3x3_subpixel(f1, u, v, tpl, tnorm, win, out):
    """out (3, 3): NCC of tpl with the windows of f1 centred on (u + dx, v + dy), dx, dy in
    -1, 0, 1, from one bilinear (n + 2)^2 patch ``win`` centred on (u, v)."""
    n = tpl.shape[0]
    m = n + 2
    c = (m - 1) / 2.0
    for i in range(m):
        for j in range(m):
            win[i, j] = _sample(f1, u - c + j, v - c + i)
    npx = n * n
    for a in range(3):
        for b in range(3):
            sw = 0.0
            sww = 0.0
            num = 0.0
            for i in range(n):
                for j in range(n):
                    w = win[a + i, b + j]
                    sw += w
                    sww += w * w
                    num += tpl[i, j] * w
            out[a, b] = _ncc(num, sw, sww, npx, tnorm)


@compiled()
def parabola_offset(a, b, c):
    """Sub-pixel offset (-0.5..0.5) of the peak b between neighbours a and c; 0 where b is
    not a maximum."""
    den = a - 2.0 * b + c
    if den >= 0:
        return 0.0
    return min(max(0.5 * (a - c) / den, -0.5), 0.5)


@compiled()
def search_patches(f0, f1, xy0, xy1, half, radius, min_std, min_ncc, passes, found, score):
    """For each pair of integer positions xy0[i] in f0 and xy1[i] in f1 ((m, 2) int64 px;
    at least ``half`` and ``half + radius`` px from the borders): the (2 half + 1)^2 patch
    of f0 at xy0[i], when its std >= min_std, searched in f1 within +-radius px of xy1[i];
    the peak located by a parabola per axis, then ``passes`` times refined on bilinear
    windows around the estimate. Where the peak NCC >= min_ncc and lies inside the search
    window: found[i] = the sub-pixel position in f1 ((m, 2) float64), score[i] = the peak
    NCC; elsewhere both stay as given (the caller's "no match")."""
    n = 2 * half + 1
    tpl = np.empty((n, n))
    res = np.empty((2 * radius + 1, 2 * radius + 1))
    work = np.empty((3, n + 2 * radius + 1, n + 2 * radius + 1))
    win = np.empty((n + 2, n + 2))
    r3 = np.empty((3, 3))
    last = 2 * radius
    for i in range(xy0.shape[0]):
        std, mean = _zero_mean_template(f0, xy0[i, 0], xy0[i, 1], half, tpl)
        if std < min_std:
            continue
        tnorm = std * n  # sqrt of the template's sum of squares
        x, y = xy1[i, 0], xy1[i, 1]
        _ncc_map(f1, x, y, radius, tpl, tnorm, mean, work, res)
        pa, pb = 0, 0
        peak = res[0, 0]
        for a in range(last + 1):
            for b in range(last + 1):
                if res[a, b] > peak:
                    peak, pa, pb = res[a, b], a, b
        if peak < min_ncc or pa == 0 or pb == 0 or pa == last or pb == last:
            continue
        u = x - radius + pb + parabola_offset(res[pa, pb - 1], res[pa, pb], res[pa, pb + 1])
        v = y - radius + pa + parabola_offset(res[pa - 1, pb], res[pa, pb], res[pa + 1, pb])
        for _ in range(passes):
            _ncc_3x3_subpixel(f1, u, v, tpl, tnorm, win, r3)
            u += parabola_offset(r3[1, 0], r3[1, 1], r3[1, 2])
            v += parabola_offset(r3[0, 1], r3[1, 1], r3[2, 1])
        found[i, 0] = u
        found[i, 1] = v
        score[i] = peak
