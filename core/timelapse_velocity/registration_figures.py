"""Diagnostic figures of the registration: matches side by side, residual and held-out maps.

PNG files written atomically; images are reduced to the figure's width before drawing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .plotting import agg_figure, imshow_reduced, save_png


def plot_matches(path, real, synth, matches, inliers, title="", max_lines=150):
    """Side-by-side real | synthetic image: match points, with up to ``max_lines`` lines each
    for inliers (green) and rejected matches (red)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = real.shape[:2]
    canvas = np.zeros((max(h, synth.shape[0]), w + synth.shape[1], 3), np.uint8)
    canvas[:h, :w] = real
    canvas[: synth.shape[0], w:] = synth
    fig = agg_figure((16, 16 * canvas.shape[0] / canvas.shape[1] + 0.5), dpi=100)
    ax = fig.add_axes([0, 0, 1, 0.95])
    imshow_reduced(ax, canvas, 1600)
    ax.set_axis_off()
    if matches is not None and len(matches):
        inl = np.zeros(len(matches), bool) if inliers is None else np.asarray(inliers, bool)
        from matplotlib.collections import LineCollection

        rng = np.random.default_rng(0)
        for sel, colour, lw in ((~inl, "red", 0.4), (inl, "lime", 0.6)):
            idx = np.flatnonzero(sel)
            if len(idx) > max_lines:  # a readable subset of lines; every point as a dot
                idx = rng.choice(idx, max_lines, replace=False)
            if len(idx):
                seg = np.stack([matches.xy0[idx], matches.xy1[idx] + [w, 0]], axis=1)
                ax.add_collection(LineCollection(seg, colors=colour, linewidths=lw, alpha=0.8))
            if sel.any():
                ax.scatter(matches.xy0[sel, 0], matches.xy0[sel, 1], s=1.5, c=colour, lw=0)
                ax.scatter(matches.xy1[sel, 0] + w, matches.xy1[sel, 1], s=1.5, c=colour, lw=0)
    fig.suptitle(title[:200], fontsize=10)
    save_png(fig, path)


def plot_residuals(path, real, px, residuals, rmse, heldout=None):
    """Residual vectors (projected - observed, x50) on the real image; with ``heldout``
    ((N,) px, the held-out errors of the same points) the points are coloured by it."""
    fig = agg_figure((12, 12 * real.shape[0] / real.shape[1] + 0.5), dpi=100)
    ax = fig.add_axes([0, 0, 1, 0.95])
    imshow_reduced(ax, real, 1200)
    ax.set_axis_off()
    extra = ""
    if len(px):
        ax.quiver(
            px[:, 0],
            px[:, 1],
            residuals[:, 0],
            -residuals[:, 1],
            color="yellow",
            angles="xy",
            scale_units="xy",
            scale=1 / 50.0,
            width=0.0015,
        )
        if heldout is not None and np.isfinite(heldout).any():
            h = np.asarray(heldout, float)
            ok = np.isfinite(h)
            sc = ax.scatter(
                px[ok, 0],
                px[ok, 1],
                c=np.clip(h[ok], 0, 3),
                s=3,
                cmap="magma",
                vmin=0,
                vmax=3,
                lw=0,
            )
            fig.colorbar(sc, ax=ax, fraction=0.03, pad=0.01, label="held-out error (px)")
            extra = (
                f"; held-out median {np.median(h[ok]):.2f} px, "
                f"p95 {np.percentile(h[ok], 95):.2f} px"
            )
    fig.suptitle(
        f"reprojection residuals x50 (RMSE {rmse:.2f} px, {len(px)} points{extra})", fontsize=10
    )
    save_png(fig, path)
