"""Figures (matplotlib on Agg canvases, PNG): velocity map, time series, stable vs moving,
track quick-look on the reference image, reference series comparison.

Every function writes one PNG atomically and returns its path. Velocities in m/day,
map coordinates E, N in the project CRS (metres).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..plotting import imshow_reduced, save_png, subplots
from .tables import zone_weekly_summary


def _save(fig, path) -> Path:
    return save_png(fig, path, dpi=120, bbox_inches="tight")


def _clean(velocities: pd.DataFrame) -> pd.DataFrame:
    v = velocities
    if "outlier" in v.columns:
        v = v.loc[~v["outlier"].fillna(False).astype(bool)]
    return v.loc[np.isfinite(v["v3d_m_per_day"].to_numpy(float))]


def _plot_zones(ax, zones):
    if zones is None:
        return
    for geom in zones.geometry:
        if geom is None:
            continue
        for poly in getattr(geom, "geoms", [geom]):
            x, y = poly.exterior.xy
            ax.plot(x, y, color="k", lw=0.8)


def velocity_map(
    path,
    velocities: pd.DataFrame,
    *,
    background=None,
    zones=None,
    title: str = "Mean 3D velocity per track",
) -> Path:
    """Map of per-track median velocity (m/day) at the track's first position (E, N).

    ``background``: optional ``(image, extent)``, image (H, W, 3) RGB or (H, W) hillshade,
    extent ``(xmin, xmax, ymin, ymax)`` in the project CRS. ``zones``: optional polygons.
    """
    v = _clean(velocities)
    keys = [k for k in ("batch", "track_id") if k in v.columns]
    g = v.sort_values("t_start").groupby(keys) if keys else None
    per = (
        g.agg(E=("E", "first"), N=("N", "first"), v=("v3d_m_per_day", "median"))
        if g is not None
        else v.rename(columns={"v3d_m_per_day": "v"})
    )
    fig, ax = subplots(figsize=(7, 6))
    if background is not None:
        img, extent = background
        img = np.asarray(img)
        ax.imshow(img, extent=extent, cmap="gray" if img.ndim == 2 else None, origin="upper")
    _plot_zones(ax, zones)
    if len(per):
        sc = ax.scatter(
            per["E"],
            per["N"],
            c=per["v"],
            s=12,
            cmap="viridis",
            vmin=0,
            vmax=max(np.nanpercentile(per["v"], 98), 1e-6),
        )
        fig.colorbar(sc, ax=ax, label="velocity (m/day)")
    ax.set_xlabel("E (m)")
    ax.set_ylabel("N (m)")
    ax.set_aspect("equal")
    ax.set_title(title)
    ax.ticklabel_format(useOffset=False, style="plain")
    return _save(fig, path)


def velocity_timeseries(
    path,
    velocities: pd.DataFrame,
    survey_series: pd.DataFrame | None = None,
) -> Path:
    """Interval median velocity per zone (line at interval mid-time) with the IQR band.

    ``survey_series``: optional frame with ``v_m_per_day`` and either ``time`` or
    ``t_start``/``t_end`` (plotted at the mid-time), optional ``point_id``: survey velocities.
    """
    s = zone_weekly_summary(velocities)
    fig, ax = subplots(figsize=(8, 4))
    for zone, g in s.groupby("zone", sort=True):
        mid = g["t_start"] + (g["t_end"] - g["t_start"]) / 2
        ax.plot(mid, g["median_m_per_day"], marker="o", ms=3, label=f"{zone} (median)")
        ax.fill_between(mid, g["p25_m_per_day"], g["p75_m_per_day"], alpha=0.25)
    if survey_series is not None and len(survey_series):
        sv = survey_series
        t = sv["time"] if "time" in sv else sv["t_start"] + (sv["t_end"] - sv["t_start"]) / 2
        groups = (
            sv.assign(_t=t).groupby("point_id")
            if "point_id" in sv
            else [("survey", sv.assign(_t=t))]
        )
        for pid, g in groups:
            (line,) = ax.plot(
                g["_t"], g["v_m_per_day"], ls="none", marker="s", ms=4, label=f"survey {pid}"
            )
            if "t_start" in g and "t_end" in g:  # the survey interval as a horizontal bar
                ax.hlines(g["v_m_per_day"], g["t_start"], g["t_end"], color=line.get_color(), lw=1)
    ax.set_ylabel("3D velocity (m/day)")
    ax.set_xlabel("time")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.autofmt_xdate()
    return _save(fig, path)


def reference_comparison(path, comparison: pd.DataFrame) -> Path:
    """Reference series vs image velocities per reference interval (reference_series):
    the reference as horizontal bars over its interval, the image velocity (overlap-weighted
    interval medians) as dots with the p25-p75 range, one colour per series; below, the
    difference image - reference (m/day)."""
    c = comparison
    fig, (ax, axd) = subplots(
        2, 1, figsize=(8, 5.5), sharex=True, gridspec_kw={"height_ratios": [3, 1.3]}
    )
    for (series, sel), g in c.groupby(["series", "selection"], sort=True):
        mid = g["t_start"] + (g["t_end"] - g["t_start"]) / 2
        bars = ax.hlines(
            g["v_ref_m_per_day"], g["t_start"], g["t_end"], lw=2.5, label=f"reference {series}"
        )
        colour = bars.get_color()[0] if len(bars.get_color()) else None
        v = g["v_img_m_per_day"].to_numpy(float)
        err = np.vstack(
            [
                v - g["v_img_p25_m_per_day"].to_numpy(float),
                g["v_img_p75_m_per_day"].to_numpy(float) - v,
            ]
        )
        ax.errorbar(
            mid,
            v,
            yerr=np.clip(np.nan_to_num(err), 0, None),
            fmt="o",
            ms=4,
            capsize=2,
            color=colour,
            label=f"image, {sel} (median, p25-p75)",
        )
        axd.plot(mid, g["diff_m_per_day"], marker="o", ms=3, color=colour)
    axd.axhline(0.0, color="k", lw=0.8)
    ax.set_ylabel("velocity (m/day)")
    axd.set_ylabel("image - ref (m/day)")
    axd.set_xlabel("time")
    for a in (ax, axd):
        a.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title("Reference series and image velocities")
    fig.autofmt_xdate()
    return _save(fig, path)


def stable_vs_moving(path, velocities: pd.DataFrame, lod: pd.DataFrame | None = None) -> Path:
    """Velocity distributions per zone (histograms, log-spaced bins) with the LoD marked
    (the paper's Fig. 5c style). LoD: median ``lod_m_per_day`` per zone of ``lod``."""
    v = _clean(velocities)
    fig, ax = subplots(figsize=(7, 4))
    x = v["v3d_m_per_day"].to_numpy(float)
    pos = x[x > 0]
    lo = max(pos.min() if len(pos) else 1e-4, 1e-5)
    hi = max(pos.max() if len(pos) else 1.0, lo * 10)
    bins = np.logspace(np.log10(lo), np.log10(hi), 40)
    for zone, g in v.groupby("zone", sort=True):
        ax.hist(
            np.clip(g["v3d_m_per_day"], lo, None),
            bins=bins,
            alpha=0.55,
            label=f"{zone} (n={len(g)}, median {g['v3d_m_per_day'].median():.3g} m/d)",
        )
    if lod is not None and len(lod) and "lod_m_per_day" in lod:
        for zone, val in lod.groupby("zone")["lod_m_per_day"].median().items():
            ax.axvline(val, color="k", ls="--", lw=1)
            ax.text(val, ax.get_ylim()[1] * 0.95, f" LoD {zone}: {val:.3g}", fontsize=7, va="top")
    ax.set_xscale("log")
    ax.set_xlabel("3D velocity (m/day)")
    ax.set_ylabel("number of track intervals")
    ax.legend(fontsize=7)
    return _save(fig, path)


def track_quicklook(
    path, image: np.ndarray, tracks: pd.DataFrame, *, scale: float = 1.0, max_tracks: int = 2000
) -> Path:
    """Displacement vectors (first -> last valid position per track, pixels) on ``image``
    (H, W, 3) RGB or (H, W) grey. ``tracks``: frame with track_id (+ batch), frame, x, y
    (pixel column/row); ``scale`` multiplies the drawn vectors."""
    img = np.asarray(image)
    h, w = img.shape[:2]
    fig, ax = subplots(figsize=(10, 10 * h / max(w, 1)))
    imshow_reduced(ax, img, 1200, cmap="gray" if img.ndim == 2 else None)
    t = tracks
    if "valid" in t.columns:
        t = t.loc[t["valid"].fillna(False).astype(bool)]
    t = t.loc[np.isfinite(t[["x", "y"]].to_numpy(float)).all(axis=1)]
    keys = [k for k in ("batch", "track_id") if k in t.columns]
    if len(t):
        g = t.sort_values("frame").groupby(keys)
        ends = g.agg(x0=("x", "first"), y0=("y", "first"), x1=("x", "last"), y1=("y", "last"))
        ends = ends.iloc[:max_tracks]
        dx, dy = ends["x1"] - ends["x0"], ends["y1"] - ends["y0"]
        mag = np.hypot(dx, dy)
        q = ax.quiver(
            ends["x0"],
            ends["y0"],
            dx * scale,
            dy * scale,
            mag,
            angles="xy",
            scale_units="xy",
            scale=1,
            cmap="plasma",
            width=0.002,
        )
        fig.colorbar(q, ax=ax, label="displacement (px)", shrink=0.6)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_axis_off()
    ax.set_title(f"track displacements (x{scale:g})")
    return _save(fig, path)
