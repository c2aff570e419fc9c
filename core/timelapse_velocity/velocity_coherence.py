"""Velocities that disagree with their neighbours': mismatches, not motion.

Ground moves coherently: within one interval and one zone, a velocity whose vector differs
from the median vector of its ``neighbours`` nearest velocities (by reference-image position
``x_px``, ``y_px``; the same batch) by more than ``sigma_factor`` times the combined 1-sigma
error - its own ``sigma_m / dt_days`` and 1.25 x the neighbours' median of that over
sqrt(``neighbours``) for their median - and by more than ``strain`` times the neighbours'
median speed (real variation of the motion) is a wrong match that NCC did not reveal.

Only ground that should not move is judged (the LoD's ground: ``stable``, with
``lod_ground = "outside_moving"`` also ``unassigned``). Measured on the synthetic scene
family (LightGlue, 10 scenes, ``sigma_factor`` 3): 0.02-3 % of the stable velocities are
flagged, s2026-04's stable p95 of speed / sigma_v falls from 2.25 to 1.6 (its tail: isolated
wrong matches, their neighbours' speed 0.2-0.56 sigma). In moving zones the motion itself
varies over the neighbours' spacing (a lobe's front and edges): judged there, 8-23 % of the
moving velocities were flagged, 20-42 % of the fastest tenth, mostly correct ones (s2026-04,
-06: as close to the truth as the kept ones). Vectors: (dx_m, dy_m, dz_m) / dt_days, m/day in
the project CRS.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from .errors import InputError

__all__ = ["incoherent_velocities"]

#: the columns the check needs; a table without one of them is not judged
NEEDED = ("x_px", "y_px", "dx_m", "dy_m", "dz_m", "dt_days", "sigma_m")
#: the spread of the median of k normal values, in units of one value's sigma / sqrt(k)
MEDIAN_SPREAD = 1.25


def incoherent_velocities(
    vel: pd.DataFrame,
    *,
    zones: tuple[str, ...] = ("stable",),
    neighbours: int = 8,
    sigma_factor: float = 3.0,
    strain: float = 0.25,
) -> np.ndarray:
    """(N,) bool: the rows of ``vel`` (the velocities table: batch, t_start, t_end, zone,
    x_px, y_px, dx_m, dy_m, dz_m, dt_days, sigma_m) whose velocity disagrees with their
    neighbours' (module doc), among the rows of ``zones`` (the ground that should not move;
    see the module doc for why moving zones are not judged). Rows without a finite vector,
    sigma or position, groups with at most ``neighbours`` usable rows and tables without
    one of :data:`NEEDED` (or without ``zone``) are never flagged. ``sigma_factor`` 0:
    none."""
    if neighbours < 1 or sigma_factor < 0 or strain < 0:
        raise InputError(
            "velocity coherence: expected neighbours >= 1, sigma_factor >= 0 and strain >= 0, "
            f"got {neighbours!r}, {sigma_factor!r}, {strain!r}",
            key="kinematics.coherence_sigma",
        )
    out = np.zeros(len(vel), bool)
    if not sigma_factor or vel.empty or not {*NEEDED, "zone"} <= set(vel.columns):
        return out  # off, or nothing to judge by (e.g. tracks without sigma_m or pixels)
    dt = vel["dt_days"].to_numpy(float)
    vec = vel[["dx_m", "dy_m", "dz_m"]].to_numpy(float) / dt[:, None]
    sig = vel["sigma_m"].to_numpy(float) / dt
    xy = vel[["x_px", "y_px"]].to_numpy(float)
    usable = np.isfinite(vec).all(axis=1) & np.isfinite(sig) & np.isfinite(xy).all(axis=1)
    usable &= vel["zone"].isin(zones).to_numpy()
    keys = [c for c in ("batch", "t_start", "t_end", "zone") if c in vel.columns]
    for idx in vel.groupby(keys, sort=False, dropna=False).indices.values():
        idx = idx[usable[idx]]
        if len(idx) <= neighbours:
            continue
        _, nb = cKDTree(xy[idx]).query(xy[idx], k=neighbours + 1)
        others = idx[nb[:, 1:]]  # (m, k) rows of each one's nearest others
        med = np.median(vec[others], axis=1)
        sigma = np.hypot(
            sig[idx], MEDIAN_SPREAD * np.median(sig[others], axis=1) / np.sqrt(neighbours)
        )
        limit = np.maximum(sigma_factor * sigma, strain * np.linalg.norm(med, axis=1))
        out[idx] = np.linalg.norm(vec[idx] - med, axis=1) > limit
    return out
