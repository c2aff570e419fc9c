"""Sub-pixel image sampling in compiled loops (numba), shared by the tracker's LK kernels
and the registration's dense matching."""
from __future__ import annotations

import numpy as np

from .jit import FAST_MATH, compiled


@compiled(fastmath=set(FAST_MATH))
def bilinear_window(img, x, y, half, out, stride):
    """Sample the window of img (H, W) centred on (x, y) px into out (flat, float32): 2 half
    + 1 rows of ``stride`` >= 2 half + 1 samples each, from column x - half on (samples
    beyond the window are whatever lies to its right); bilinear, border replicated (as
    cv2.getRectSubPix for odd sizes). Pixels (x, y) = (column, row), origin at the centre
    of the top-left pixel."""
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
            ra = img[y0 + r, x0:x0 + stride + 1]
            rb = img[y0 + r + 1, x0:x0 + stride + 1]
            o = out[r * stride:(r + 1) * stride]
            for c in range(stride):
                o[c] = (w00 * np.float32(ra[c]) + w01 * np.float32(ra[c + 1])
                        + w10 * np.float32(rb[c]) + w11 * np.float32(rb[c + 1]))
    else:
        k = 0
        for r in range(size):
            ya = min(max(y0 + r, 0), h - 1)
            yb = min(max(y0 + r + 1, 0), h - 1)
            for c in range(stride):
                xa = min(max(x0 + c, 0), w - 1)
                xb = min(max(x0 + c + 1, 0), w - 1)
                out[k] = (w00 * np.float32(img[ya, xa]) + w01 * np.float32(img[ya, xb])
                          + w10 * np.float32(img[yb, xa]) + w11 * np.float32(img[yb, xb]))
                k += 1
