"""Where to track: query grids, patches around named points, batch layout, usable-area mask.

Pixels are ``(x, y)`` = (column, row), origin at the centre of the top-left pixel.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import cv2
import numpy as np
import pandas as pd

from ..errors import InputError
from ..nanstats import nanmedian
from .base import FLAG_LOST, FLAG_UNSTABLE_FRAME

if TYPE_CHECKING:
    import pandas as pd


def _axis(n: int, size: int, margin: float) -> np.ndarray:
    if n == 1:
        return np.array([(size - 1) / 2.0])
    return margin + np.arange(n) / (n - 1) * (size - 2 * margin)


def _grid(nx: int, ny: int, width: int, height: int, margin: float) -> np.ndarray:
    xs = _axis(nx, width, margin)
    ys = _axis(ny, height, margin)
    gx, gy = np.meshgrid(xs, ys)  # row-major: point id = row * nx + column
    return np.column_stack([gx.ravel(), gy.ravel()])


def _shape_for(
    n: int, width: int, height: int, margin: float, square_ok: bool = True
) -> tuple[int, int]:
    side = math.isqrt(n)
    if square_ok and side * side == n:
        return side, side  # the paper's layout: a square number -> side x side
    aspect = max(width - 2 * margin, 1) / max(height - 2 * margin, 1)
    nx = max(1, int(round(math.sqrt(n * aspect))))
    ny = max(1, int(round(n / nx)))
    return nx, ny


def _inside(mask: np.ndarray, xy: np.ndarray) -> np.ndarray:
    col = np.clip(np.rint(xy[:, 0]).astype(int), 0, mask.shape[1] - 1)
    row = np.clip(np.rint(xy[:, 1]).astype(int), 0, mask.shape[0] - 1)
    return mask[row, col]


def grid_queries(
    width: int, height: int, n_points: int, mask: np.ndarray | None = None, margin: float = 8
) -> np.ndarray:
    """Regular grid of about ``n_points`` query points -> (N, 2) float64 px.

    Without a mask and with a square ``n_points`` (e.g. 2025) this is the paper's layout:
    ``x = margin + i/(n-1) * (W - 2 margin)``, likewise y, ordered row by row (point id =
    row * n + column). Otherwise the grid follows the image aspect. With ``mask`` ((H, W)
    bool, True = usable) the grid is densified so that about ``n_points`` fall inside it,
    and only those are returned.
    """
    if n_points < 1:
        raise InputError(f"expected n_points >= 1, got {n_points}", key="tracking.grid_points")
    if width <= 2 * margin or height <= 2 * margin:
        raise InputError(f"image {width}x{height} too small for margin {margin}", key="margin")
    if mask is None:
        return _grid(*_shape_for(n_points, width, height, margin), width, height, margin)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != (height, width):
        raise InputError(
            f"mask shape {mask.shape} does not match image {(height, width)}", key="mask"
        )
    if not mask.any():
        return np.zeros((0, 2))
    target = n_points
    best = None
    for _ in range(8):
        nx, ny = _shape_for(max(int(round(target)), 1), width, height, margin, square_ok=False)
        xy = _grid(nx, ny, width, height, margin)
        kept = xy[_inside(mask, xy)]
        if best is None or abs(len(kept) - n_points) < abs(len(best) - n_points):
            best = kept
        if len(kept) == 0 or abs(len(kept) - n_points) <= max(1, 0.02 * n_points):
            break
        target = target * n_points / max(len(kept), 1)
        if target > 50 * n_points:
            break
    return best


#: closest spacing of the extra stable-zone queries (px): about 0.4 of the default KLT window
#: (21 px; neighbouring windows overlap, so their noise is partly shared).
MIN_ZONE_SPACING_PX = 8.0


def zone_queries(
    masks,
    n_per_zone: int,
    *,
    usable: np.ndarray | None = None,
    min_spacing_px: float = MIN_ZONE_SPACING_PX,
    margin: float = 8,
) -> np.ndarray:
    """A regular grid of about ``n_per_zone`` queries inside each mask -> (M, 2) px.

    ``masks``: list of (H, W) bool (e.g. one per stable polygon), ANDed with ``usable``
    ((H, W) bool) and kept ``margin`` px from the image edge. A zone whose area cannot hold
    ``n_per_zone`` points ``min_spacing_px`` apart gets area / spacing^2 of them (none when
    that is below 1). Each zone's grid spans its bounding box (:func:`grid_queries` on the
    crop), so a small zone is as dense as a large one. ``n_per_zone = 0``: no points.
    """
    if n_per_zone < 0:
        raise InputError(
            f"expected stable_points >= 0, got {n_per_zone}", key="tracking.stable_points"
        )
    parts = [np.zeros((0, 2))]
    if n_per_zone == 0:
        return parts[0]
    for m in masks:
        m = np.asarray(m, dtype=bool).copy()
        if usable is not None:
            m &= np.asarray(usable, dtype=bool)
        m[: int(margin)], m[m.shape[0] - int(margin) :] = False, False
        m[:, : int(margin)], m[:, m.shape[1] - int(margin) :] = False, False
        n = min(n_per_zone, int(m.sum() / min_spacing_px**2))
        if n < 1:
            continue
        rows, cols = np.nonzero(m)
        r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
        crop = m[r0:r1, c0:c1]
        if crop.shape[0] < 3 or crop.shape[1] < 3:
            continue
        xy = grid_queries(crop.shape[1], crop.shape[0], n, mask=crop, margin=1.0)
        parts.append(xy + np.array([c0, r0], float))
    return np.concatenate(parts)


def patch_queries(points: np.ndarray, patch: int = 5, spacing: float = 1.0) -> np.ndarray:
    """``patch x patch`` queries centred on each point -> (M * patch * patch, 2) px.

    Rows ``m * patch**2 ... (m + 1) * patch**2 - 1`` belong to point m; ``spacing`` in px.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if patch < 1:
        raise InputError(f"expected patch >= 1, got {patch}", key="tracking.patch")
    offs = (np.arange(patch) - (patch - 1) / 2.0) * spacing
    ox, oy = np.meshgrid(offs, offs)
    offsets = np.column_stack([ox.ravel(), oy.ravel()])  # (P, 2)
    return (points[:, None, :] + offsets[None, :, :]).reshape(-1, 2)


def patch_median(xy: np.ndarray, patch: int) -> np.ndarray:
    """Median trajectory of each patch: (S, M * patch**2, 2) -> (S, M, 2), NaN-aware.

    The median displacement of the patch from frame 0 is added to the patch centre, so a
    patch that loses some points keeps the centre it started at.
    """
    xy = np.asarray(xy, dtype=np.float64)
    p2 = patch * patch
    s, n, _ = xy.shape
    if n % p2:
        raise InputError(
            f"expected a multiple of {p2} points for patch={patch}, got {n}", key="patch"
        )
    grouped = xy.reshape(s, n // p2, p2, 2)
    centre0 = grouped[0].mean(axis=1)  # the queries are symmetric around the centre
    disp = grouped - grouped[0:1]
    return centre0[None] + nanmedian(disp, axis=2)  # all-NaN slices -> NaN


def patch_flags(flags: np.ndarray, xy: np.ndarray, patch: int) -> np.ndarray:
    """Flags of each patch's median trajectory: (S, M * patch**2) uint8 flags and
    (S, M * patch**2, 2) positions -> (S, M) uint8.

    FLAG_LOST when fewer than half of the patch's points are usable in that frame (finite,
    neither lost nor in an unstable frame): the median of the rest is then not robust;
    otherwise the patch is usable even though some of its points were lost. The other bits
    (interpolated, unstable frame, forward-backward failure) are set when any point has them.
    """
    flags = np.asarray(flags, np.uint8)
    p2 = patch * patch
    s, n = flags.shape
    if n % p2:
        raise InputError(
            f"expected a multiple of {p2} points for patch={patch}, got {n}", key="patch"
        )
    f = flags.reshape(s, n // p2, p2)
    usable = np.isfinite(np.asarray(xy, np.float64)).all(axis=-1).reshape(s, n // p2, p2) & (
        (f & (FLAG_LOST | FLAG_UNSTABLE_FRAME)) == 0
    )
    out = np.bitwise_or.reduce(f, axis=2) & np.uint8(~FLAG_LOST & 0xFF)
    out[2 * usable.sum(axis=2) < p2] |= FLAG_LOST
    return out


def read_named_points(path) -> pd.DataFrame:
    """Named points to track (``tracking.points``: CSV with x, y in reference-frame pixels
    and an optional id) -> DataFrame[name, x, y]; empty without a file."""
    if path is None:
        return pd.DataFrame(columns=["name", "x", "y"])
    df = pd.read_csv(path)
    cols = {c.lower(): c for c in df.columns}
    if not {"x", "y"} <= set(cols):
        raise InputError(
            "expected columns id, x, y (reference-frame pixels)", path=path, key="tracking.points"
        )
    ids = df[cols["id"]] if "id" in cols else df.index
    return pd.DataFrame(
        {
            "name": ids.astype(str),
            "x": df[cols["x"]].astype(float),
            "y": df[cols["y"]].astype(float),
        }
    )


def batch_ranges(n_frames: int, batch_frames: int, overlap: int = 1) -> list[tuple[int, int]]:
    """Split ``n_frames`` into batches of ``batch_frames`` -> [(start, stop)], stop exclusive.

    ``overlap=1``: the last frame of a batch is the first of the next, so every interval
    between consecutive frames lies in some batch; ``overlap=0`` is the paper's layout.
    A short tail batch is kept when it has >= 2 frames.
    """
    if batch_frames < 2:
        raise InputError(
            f"expected batch_frames >= 2, got {batch_frames}", key="tracking.batch_frames"
        )
    if not 0 <= overlap < batch_frames:
        raise InputError(
            f"expected 0 <= overlap < batch_frames, got {overlap}", key="tracking.overlap"
        )
    ranges: list[tuple[int, int]] = []
    start = 0
    step = batch_frames - overlap
    while start < n_frames:
        stop = min(start + batch_frames, n_frames)
        if stop - start >= 2:
            ranges.append((start, stop))
        if stop == n_frames:
            break
        start += step
    return ranges


def _to_gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image[..., :3].astype(np.uint8), cv2.COLOR_RGB2GRAY)
    if image.dtype != np.uint8:
        image = np.clip(image, 0, 255).astype(np.uint8)
    return image


def detect_banner_rows(gray: np.ndarray, max_fraction: float = 0.08, dark: float = 60.0) -> int:
    """Number of dark top rows (a burnt-in text band), 0 when the top row is not dark."""
    rows = gray[: max(1, int(gray.shape[0] * max_fraction))].mean(axis=1)
    n = 0
    for value in rows:
        if value >= dark:
            break
        n += 1
    return n


def default_mask(
    image: np.ndarray,
    banner_rows: int | None = None,
    *,
    sky_brightness: float = 190.0,
    sky_texture: float = 6.0,
    margin_px: int = 8,
) -> np.ndarray:
    """Usable-area mask (H, W) bool (True = usable) excluding the text banner and the sky.

    image: (H, W) grey or (H, W, 3) RGB uint8. ``banner_rows=None`` detects dark top rows
    and always drops at least the top 1.5 % (text drawn on a bright sky is not dark). Sky:
    bright, low-texture pixels (or very dark low-texture vignetting) connected to the top
    edge, grown by ``margin_px``.
    """
    gray = _to_gray(image)
    h, w = gray.shape
    if banner_rows is None:
        banner_rows = max(detect_banner_rows(gray), int(math.ceil(0.015 * h)))
    scale = min(1.0, 512.0 / max(h, w))
    small = (
        cv2.resize(
            gray,
            (max(1, int(round(w * scale))), max(1, int(round(h * scale)))),
            interpolation=cv2.INTER_AREA,
        )
        if scale < 1
        else gray
    )
    f = small.astype(np.float32)
    k = 7
    mean = cv2.blur(f, (k, k))
    std = np.sqrt(np.maximum(cv2.blur(f * f, (k, k)) - mean * mean, 0))
    flat = std < sky_texture
    candidate = flat & ((mean > sky_brightness) | (mean < 25))
    top = int(math.ceil(banner_rows * scale)) + k  # bridge the banner edge
    candidate[:top] = True  # let the sky connect through the banner
    n, labels = cv2.connectedComponents(candidate.astype(np.uint8), connectivity=4)
    top_labels = np.unique(labels[0][candidate[0]])
    sky_small = np.isin(labels, top_labels[top_labels > 0]) & candidate
    sky = cv2.resize(sky_small.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(
        bool
    )
    if margin_px > 0 and sky.any():
        kernel = np.ones((2 * margin_px + 1, 2 * margin_px + 1), np.uint8)
        sky = cv2.dilate(sky.astype(np.uint8), kernel).astype(bool)
    usable = ~sky
    usable[:banner_rows] = False
    return usable
