"""Theoretical precision of a tracked position: the least-squares matching estimate.

A window tracker fits a translation of the frame-0 template T (``win`` x ``win`` = n
pixels) to frame t. Its covariance is ``s^2 G^-1`` with G = sum(grad T grad T^T) the
template's structure tensor and s^2 = SSD / (n - 2) the residual variance. For brightness
normalised windows the residual follows from the normalised cross-correlation (NCC) of the
match: SSD = 2 n (1 - NCC) var(T). The per-axis standard deviation is then

    sigma_px = sqrt(2 n (1 - NCC) var(T) / (n - 2) * trace(G^-1) / 2)

low for a textured window matched well, high for a flat window or a poor match; it does not
depend on the image's contrast. It is the precision of the match, not of the model: a
window that deforms (strain, perspective) is followed with a bias that NCC only partly shows.

Pixels are (x, y) = (column, row), origin at the centre of the top-left pixel.
"""

from __future__ import annotations

import cv2
import numpy as np

from .brightness import normalize_frame

#: the brightness normalisation of a tracker that does not name its own: (mode, box px)
DEFAULT_NORMALIZATION = ("local", 15)


def template_statistics(
    gray: np.ndarray, px: np.ndarray, win: int, normalization=DEFAULT_NORMALIZATION
) -> tuple[np.ndarray, np.ndarray]:
    """var(T) (N,) grey^2 and trace(G^-1) (N,) px^2/grey^2 of the ``win`` x ``win`` windows of
    the (H, W) uint8 frame ``gray`` at pixels ``px`` (N, 2) (nearest pixel; NaN outside the
    image or where G is singular), brightness-normalised as the tracker matched them
    (``normalization``: (mode, box size) of :func:`.brightness.normalize_frame`)."""
    mode, size = normalization
    n = normalize_frame(gray, mode, int(size)).astype(np.float32)
    gx = cv2.Scharr(n, cv2.CV_32F, 1, 0) / 32.0  # grey / px
    gy = cv2.Scharr(n, cv2.CV_32F, 0, 1) / 32.0
    k = (int(win), int(win))
    px = np.asarray(px, float).reshape(-1, 2)
    h, w = n.shape
    ok = np.isfinite(px).all(axis=1)
    ix = np.zeros((len(px), 2), int)
    ix[ok] = np.round(px[ok]).astype(int)
    ok &= (ix[:, 0] >= 0) & (ix[:, 0] < w) & (ix[:, 1] >= 0) & (ix[:, 1] < h)
    r, c = ix[ok, 1], ix[ok, 0]

    def box(a):
        return cv2.boxFilter(a, cv2.CV_64F, k, normalize=False, borderType=cv2.BORDER_REFLECT)[r, c]

    sxx, syy, sxy = box(gx * gx), box(gy * gy), box(gx * gy)
    area = float(k[0] * k[1])
    mean = box(n) / area
    var = box(n * n) / area - mean * mean
    det = sxx * syy - sxy * sxy
    with np.errstate(divide="ignore", invalid="ignore"):
        trinv = np.where(det > 1e-9 * (sxx + syy) ** 2, (sxx + syy) / det, np.nan)
    out_var = np.full(len(px), np.nan)
    out_tr = np.full(len(px), np.nan)
    out_var[ok], out_tr[ok] = var, trinv
    return out_var, out_tr


def match_sigma(ncc: np.ndarray, var: np.ndarray, trinv: np.ndarray, win: int) -> np.ndarray:
    """Per-axis precision (px) of matches with normalised cross-correlation ``ncc`` (S, N)
    (values outside 0..1 clipped) of templates with :func:`template_statistics` ``var``,
    ``trinv`` (N,); 0 for a perfect match, NaN where the template is degenerate."""
    n = float(int(win) * int(win))
    c = np.clip(np.asarray(ncc, float), 0.0, 1.0)
    s2 = 2.0 * n * (1.0 - c) * var / (n - 2.0) * trinv / 2.0
    return np.sqrt(s2)
