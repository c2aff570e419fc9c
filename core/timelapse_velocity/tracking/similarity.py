"""Normalised cross-correlation of image windows against templates (numba kernels in
``_kernels_similarity``).

A window or template of k pixels is kept as its "unit row": the k values minus their mean,
divided by their Euclidean norm (all zeros for a flat window), so that the NCC of two of
them is one dot product in -1..1.
"""

from __future__ import annotations

import cv2
import numpy as np

from ._kernels_similarity import FLAT, copy_rows, ncc_two, unit_rows

__all__ = ["FLAT", "copy_rows", "ncc", "ncc_two", "patches", "unit_rows"]


def patches(image: np.ndarray, xy: np.ndarray, half: int) -> np.ndarray:
    """(n, 2T+1, 2T+1) float32 sub-pixel patches centred on xy (bilinear, 1/32 px steps,
    border replicated; one cv2.remap per 1500 patches)."""
    xy = np.asarray(xy, np.float32).reshape(-1, 2)
    size = 2 * half + 1
    out = np.empty((len(xy), size, size), np.float32)
    off = np.arange(-half, half + 1, dtype=np.float32)
    chunk = 32000 // size  # remap maps must stay below 32767 rows
    for a in range(0, len(xy), chunk):
        part = xy[a : a + chunk]
        m = len(part)
        mx = np.broadcast_to(part[:, 0, None, None] + off[None, None, :], (m, size, size))
        my = np.broadcast_to(part[:, 1, None, None] + off[None, :, None], (m, size, size))
        got = cv2.remap(
            image,
            np.ascontiguousarray(mx).reshape(m * size, size),
            np.ascontiguousarray(my).reshape(m * size, size),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        out[a : a + m] = got.reshape(m, size, size)
    return out


def ncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Zero-mean normalised cross-correlation of stacks (n, h, w) -> (n,) float in -1..1
    (0 where either is flat)."""
    a = a.reshape(len(a), -1)
    b = b.reshape(len(b), -1)
    a = a - a.mean(axis=1, keepdims=True)
    b = b - b.mean(axis=1, keepdims=True)
    den = np.sqrt((a * a).sum(axis=1) * (b * b).sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        r = (a * b).sum(axis=1) / den
    return np.where(den > 1e-6, r, 0.0)
