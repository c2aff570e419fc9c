"""matplotlib helpers of the figure modules (``registration_figures``, ``export.figures``,
``export.image_plane``): figures on their own Agg canvas (no pyplot: no global state, so a
figure can be drawn in any thread), atomic PNG writing, images drawn reduced to the
figure's size."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from .io_utils import atomic_path


def agg_figure(figsize, dpi: float | None = None):
    """A matplotlib Figure of ``figsize`` (w, h) inches on an Agg canvas of its own."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def subplots(*grid, figsize, **kwargs):
    """(fig, axes) like ``pyplot.subplots(*grid, figsize=..., **kwargs)`` on an
    :func:`agg_figure`."""
    fig = agg_figure(figsize)
    return fig, fig.subplots(*grid, **kwargs)


def save_png(fig, path, **savefig) -> Path:
    """Write the matplotlib figure ``fig`` as a PNG atomically (a killed run never leaves
    half a file), zlib level 1: the figures hold photos, which compress little better at
    higher levels (a 1600 x 650 px match figure: 863 KiB against 890 KiB at level 6, in half
    the time). ``savefig``: further ``Figure.savefig`` arguments (dpi, bbox_inches)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", pil_kwargs={"compress_level": 1}, **savefig)
    return path


def imshow_reduced(ax, img, width_px: int, **imshow):
    """``img`` (H, W[, 3]) drawn in its own pixel coordinates (x = column, y = row, centres
    at integers), reduced by an integer factor to at most about ``width_px`` columns first
    (the figure's width: matplotlib spends seconds reducing a 2048-4096 px image at each
    draw) -> the AxesImage. ``imshow``: further ``Axes.imshow`` arguments (cmap)."""
    img = np.asarray(img)
    h, w = img.shape[:2]
    f = max(1, math.ceil(w / width_px))
    small = cv2.resize(img, (w // f, h // f), interpolation=cv2.INTER_AREA) if f > 1 else img
    return ax.imshow(small, extent=(-0.5, w - 0.5, h - 0.5, -0.5), **imshow)
