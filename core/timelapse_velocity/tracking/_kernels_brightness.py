"""Compiled loops of :mod:`~timelapse_velocity.tracking.brightness` (numba, ``jit.compiled``).

Images (H, W) uint8, gain/offset fields float32.
"""

from __future__ import annotations

import numpy as np

from ..jit import compiled


@compiled()
def _block_means4(gray, out):
    """out (H/4, W/4) uint8 = rint(sum of each 4x4 block / 16), H and W multiples of 4."""
    h, w = out.shape
    acc = np.empty(4 * w, np.int32)
    for r in range(h):
        a = gray[4 * r]
        b = gray[4 * r + 1]
        c = gray[4 * r + 2]
        d = gray[4 * r + 3]
        for x in range(4 * w):
            acc[x] = np.int32(a[x]) + np.int32(b[x]) + np.int32(c[x]) + np.int32(d[x])
        dst = out[r]
        for i in range(w):
            s = acc[4 * i] + acc[4 * i + 1] + acc[4 * i + 2] + acc[4 * i + 3]
            dst[i] = np.uint8(np.rint(np.float32(s) * np.float32(0.0625)))
    return out


@compiled()  # no fast-math: the same float32 arithmetic as NumPy's
def _gain_offset(mean, sq):
    """Gain 40 / (std + 2) and offset 128 - mean gain (h, w) float32 from the box mean and
    box mean of squares (h, w) float32."""
    h, w = mean.shape
    gain = np.empty((h, w), np.float32)
    offset = np.empty((h, w), np.float32)
    for r in range(h):
        for c in range(w):
            m = mean[r, c]
            var = max(sq[r, c] - m * m, np.float32(0.0))
            g = np.float32(40.0) / (np.sqrt(var) + np.float32(2.0))
            gain[r, c] = g
            offset[r, c] = np.float32(128.0) - m * g
    return gain, offset


@compiled(fast=True)
def _apply_rows(gray, rows_g, rows_b, out):
    """out (H, W) uint8 = saturate(round(gray * G + B)), G and B interpolated between the
    (h, W) float32 rows rows_g / rows_b (pixel centres aligned, edges clamped)."""
    H, W = gray.shape
    h = rows_g.shape[0]
    sy = h / H
    for r in range(H):
        v = (r + 0.5) * sy - 0.5
        if v < 0.0:
            v = 0.0
        j = min(int(v), h - 1)
        j1 = min(j + 1, h - 1)
        fy = np.float32(v - j)
        g0 = rows_g[j]
        g1 = rows_g[j1]
        b0 = rows_b[j]
        b1 = rows_b[j1]
        src = gray[r]
        dst = out[r]
        for c in range(W):
            val = (
                (g0[c] + fy * (g1[c] - g0[c])) * np.float32(src[c])
                + (b0[c] + fy * (b1[c] - b0[c]))
                + np.float32(0.5)
            )
            val = min(max(val, np.float32(0.0)), np.float32(255.0))
            dst[c] = np.int32(val)
    return out
