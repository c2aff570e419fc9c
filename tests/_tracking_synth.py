"""Synthetic image sequences with exact, known sub-pixel motion for tracking tests."""
from __future__ import annotations

import cv2
import numpy as np

RECT = (120.0, 80.0, 220.0, 170.0)  # moving patch in frame-0 pixels: x0, y0, x1, y1
STEP = np.array([0.73, 0.41])       # patch motion per frame (px)


def texture(width=320, height=240, seed=0, sigma=2.0):
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.normal(size=(height, width)).astype(np.float32), (0, 0), sigma)
    noise = (noise - noise.mean()) / noise.std()
    return np.clip(128 + 40 * noise, 0, 255).astype(np.float32)


def in_rect(xy, rect=RECT, pad=0.0):
    x0, y0, x1, y1 = rect
    return (xy[..., 0] >= x0 - pad) & (xy[..., 0] <= x1 + pad) & (xy[..., 1] >= y0 - pad) & (xy[..., 1] <= y1 + pad)


def render(base, disp):
    """Frame where the RECT patch of ``base`` moved by ``disp`` (2,) px, background still."""
    h, w = base.shape
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    src = np.stack([gx - disp[0], gy - disp[1]], axis=-1)
    moving = in_rect(src)
    mx = np.where(moving, src[..., 0], gx).astype(np.float32)
    my = np.where(moving, src[..., 1], gy).astype(np.float32)
    return cv2.remap(base, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def sequence(n_frames=8, *, brightness=(), fog=(), fog_level=0.93, seed=0, width=320, height=240):
    """-> frames (list of uint8), displacement of the patch per frame (S, 2)."""
    base = texture(width, height, seed)
    rng = np.random.default_rng(seed + 1)
    frames, disps = [], []
    for t in range(n_frames):
        d = STEP * t
        img = render(base, d)
        if t in brightness:
            img = 0.6 * img + 45.0
        if t in fog:
            img = (1 - fog_level) * img + fog_level * 128.0 + rng.normal(0, 1.5, img.shape)
        frames.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
        disps.append(d)
    return frames, np.array(disps)


def truth(queries, disps):
    """(S, N, 2) true positions of frame-0 queries."""
    moving = in_rect(queries)
    return queries[None] + disps[:, None, :] * moving[None, :, None]


def clean_queries(width=320, height=240, step=12, margin=20):
    """Grid queries away from the patch edges (no occlusion) -> (N, 2), moving (N,) bool."""
    xs = np.arange(margin, width - margin + 1, step, dtype=float)
    ys = np.arange(margin, height - margin + 1, step, dtype=float)
    gx, gy = np.meshgrid(xs, ys)
    q = np.column_stack([gx.ravel(), gy.ravel()])
    inner = in_rect(q, (RECT[0] + 14, RECT[1] + 14, RECT[2] - 14, RECT[3] - 14))
    outer = ~in_rect(q, pad=22)
    keep = inner | outer
    return q[keep], inner[keep]
