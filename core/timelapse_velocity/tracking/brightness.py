"""Brightness normalisation of frames before tracking (robust to gain/offset changes).

The "local" normalisation maps each pixel to 128 + 40 (I - local mean) / (local std + 2).
Mean and std are smooth fields, so they are estimated at 1/4 resolution (4x4 block means,
then ``size`` px boxes) and applied at full resolution in one pass; every step costs about
one pass over the image (a 2048x1536 frame in 3-5 ms on one core of the benchmark machine,
OpenCV's resize and a NumPy formula took 7-10 ms).
"""

from __future__ import annotations

import cv2
import numpy as np

from ..errors import InputError
from ._kernels_brightness import _apply_rows, _block_means4, _gain_offset


def normalize_frame(gray: np.ndarray, mode: str = "local", size: int = 15) -> np.ndarray:
    """Brightness-normalised copy of an (H, W) uint8 image -> (H, W) uint8.

    "local": 128 + 40 (I - local mean) / (local std + 2), with mean and std over ``size`` px
    boxes estimated at 1/4 resolution (:func:`quarter`), a smooth gain/offset field applied
    at full resolution (:func:`apply_gain_offset`); "clahe": OpenCV CLAHE; "none": the image
    itself.
    """
    if mode == "none":
        return np.ascontiguousarray(gray)
    if mode == "clahe":
        return cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(gray)
    if mode != "local":
        raise InputError(
            f"unknown normalize mode {mode!r}; expected 'local', 'clahe' or 'none'",
            key="tracking.normalize",
        )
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
    h, w = gray.shape
    if h % 4 or w % 4 or h < 4 or w < 4:
        return cv2.resize(gray, (max(1, w // 4), max(1, h // 4)), interpolation=cv2.INTER_AREA)
    return _block_means4(gray, np.empty((h // 4, w // 4), np.uint8))


def apply_gain_offset(
    gray: np.ndarray, gain: np.ndarray, offset: np.ndarray, out: np.ndarray | None = None
) -> np.ndarray:
    """saturate(round(gray * G + B)) (H, W) uint8, G and B the (h, w) float32 fields gain /
    offset upsampled bilinearly to (H, W) (pixel centres aligned, edges clamped: as
    cv2.resize INTER_LINEAR): each row of the fields stretched to full width by OpenCV, the
    interpolation between rows and the product in one compiled pass."""
    H, W = gray.shape
    h = gain.shape[0]
    rows_g = cv2.resize(
        np.ascontiguousarray(gain, np.float32), (W, h), interpolation=cv2.INTER_LINEAR
    )
    rows_b = cv2.resize(
        np.ascontiguousarray(offset, np.float32), (W, h), interpolation=cv2.INTER_LINEAR
    )
    if out is None:
        out = np.empty((H, W), np.uint8)
    return _apply_rows(np.ascontiguousarray(gray), rows_g.reshape(h, W), rows_b.reshape(h, W), out)
