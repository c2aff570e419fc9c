"""Brightness normalisation of frames before tracking (robust to gain/offset changes).

The "local" normalisation maps each pixel to 128 + 40 (I - local mean) / (local std + 2).
Mean and std are smooth fields, so they are estimated at 1/4 resolution (4x4 block means,
then ``size`` px boxes) and applied at full resolution in one pass; every step costs about
one pass over the image (a 2048x1536 frame in 3-5 ms on one core of the benchmark machine,
OpenCV's resize and a NumPy formula took 7-10 ms).
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..jit import compiled


def normalize_frame(gray: np.ndarray, mode: str = "local", size: int = 15) -> np.ndarray:
    """Brightness-normalised copy of an (H, W) uint8 image -> (H, W) uint8.

    "local": 128 + 40 (I - local mean) / (local std + 2), with mean and std over ``size`` px
    boxes estimated at 1/4 resolution (:func:`quarter`), a smooth gain/offset field applied
    at full resolution (:func:`apply_gain_offset`); "clahe": OpenCV CLAHE; "none": the image
    itself.
    """
    import cv2

    if mode == "none":
        return np.ascontiguousarray(gray)
    if mode == "clahe":
        return cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(gray)
    if mode != "local":
        raise InputError(f"unknown normalize mode {mode!r}; expected 'local', 'clahe' or 'none'",
                         key="tracking.normalize")
    gray = np.ascontiguousarray(gray)
    small = quarter(gray).astype(np.float32)
    k = max(3, size // 4)
    mean = cv2.boxFilter(small, -1, (k, k), borderType=cv2.BORDER_REFLECT)
    sq = cv2.sqrBoxFilter(small, cv2.CV_32F, (k, k), borderType=cv2.BORDER_REFLECT)
    gain, offset = _gain_offset(mean, sq)
    return apply_gain_offset(gray, gain, offset)


def quarter(gray: np.ndarray) -> np.ndarray:
    """(H // 4, W // 4) uint8 area-average of an (H, W) uint8 image: equal to
    ``cv2.resize(gray, (W // 4, H // 4), interpolation=cv2.INTER_AREA)`` (4x4 block means
    rounded half to even when H and W are multiples of 4 - a compiled pass, ~4x faster than
    OpenCV's general area path it takes for a factor of 4 - OpenCV's resize otherwise)."""
    import cv2

    h, w = gray.shape
    if h % 4 or w % 4 or h < 4 or w < 4:
        return cv2.resize(gray, (max(1, w // 4), max(1, h // 4)), interpolation=cv2.INTER_AREA)
    return _block_means4(gray, np.empty((h // 4, w // 4), np.uint8))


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


@compiled()           # no fast-math: the same float32 arithmetic as NumPy's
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


def apply_gain_offset(gray: np.ndarray, gain: np.ndarray, offset: np.ndarray,
                      out: np.ndarray | None = None) -> np.ndarray:
    """saturate(round(gray * G + B)) (H, W) uint8, G and B the (h, w) float32 fields gain /
    offset upsampled bilinearly to (H, W) (pixel centres aligned, edges clamped: as
    cv2.resize INTER_LINEAR): each row of the fields stretched to full width by OpenCV, the
    interpolation between rows and the product in one compiled pass."""
    import cv2

    H, W = gray.shape
    h = gain.shape[0]
    rows_g = cv2.resize(np.ascontiguousarray(gain, np.float32), (W, h),
                        interpolation=cv2.INTER_LINEAR)
    rows_b = cv2.resize(np.ascontiguousarray(offset, np.float32), (W, h),
                        interpolation=cv2.INTER_LINEAR)
    if out is None:
        out = np.empty((H, W), np.uint8)
    return _apply_rows(np.ascontiguousarray(gray), rows_g.reshape(h, W),
                       rows_b.reshape(h, W), out)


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
            val = (g0[c] + fy * (g1[c] - g0[c])) * np.float32(src[c]) \
                + (b0[c] + fy * (b1[c] - b0[c])) + np.float32(0.5)
            val = min(max(val, np.float32(0.0)), np.float32(255.0))
            dst[c] = np.int32(val)
    return out
