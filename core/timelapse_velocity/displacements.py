"""Displacements of back-projected tracks between consecutive frames (the first step of the
kinematics, without zones, LoD or outliers).

Input ``tracks3d``: one row per track per frame of its batch (columns in
:data:`COLUMN_MEANING`; E, N, H in metres in the project CRS, time timezone-aware). Output:
one row per track per interval, displacements in metres, velocities in m/day (86 400 s),
angles in degrees.
"""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd

from .errors import InputError, require_columns
from .tracking.base import FLAG_FILLED, FLAG_INTERPOLATED

log = logging.getLogger(__name__)

SECONDS_PER_DAY = 86400.0
REQUIRED_COLUMNS = ("track_id", "frame", "time", "E", "N", "H", "valid")


#: what each required column of a 3D point table holds (the error messages say it)
COLUMN_MEANING = {
    "track_id": "the point's id, the same in every frame",
    "frame": "integer frame number, increasing in time",
    "time": "timezone-aware datetime of the frame",
    "E": "easting (m, project CRS)",
    "N": "northing (m, project CRS)",
    "H": "height (m)",
    "valid": "bool, the position is usable",
}


#: the columns of a tracks3d table that its exports (trajectories, LAZ points) need
POSITION_COLUMNS = ("batch", "track_id", "frame", "time", "E", "N", "H")


def usable_positions(tracks3d: pd.DataFrame, *, path=None) -> pd.DataFrame:
    """The rows of ``tracks3d`` (:data:`POSITION_COLUMNS` required; InputError naming
    ``path`` otherwise) with finite E, N, H that are ``valid`` where that column is given."""
    require_columns(tracks3d, POSITION_COLUMNS, "tracks3d", path=path)
    ok = np.isfinite(tracks3d[["E", "N", "H"]].to_numpy(float)).all(axis=1)
    if "valid" in tracks3d.columns:
        ok &= tracks3d["valid"].fillna(False).astype(bool).to_numpy()
    return tracks3d.loc[ok]


def check_track_columns(tracks3d: pd.DataFrame) -> None:
    """InputError naming what a tracks3d table lacks: a required column, numeric E, N, H."""
    require_columns(tracks3d, REQUIRED_COLUMNS, "tracks3d", meaning=COLUMN_MEANING)
    for c in ("E", "N", "H"):
        if not pd.api.types.is_numeric_dtype(tracks3d[c]):
            raise InputError(
                f"tracks3d column {c!r} must be numeric ({COLUMN_MEANING[c]}), "
                f"got {tracks3d[c].dtype}",
                key=f"tracks3d.{c}",
            )
    if not pd.api.types.is_integer_dtype(tracks3d["frame"]):
        raise InputError(
            f"tracks3d column 'frame' must be integers ({COLUMN_MEANING['frame']}),"
            f" got {tracks3d['frame'].dtype}",
            key="tracks3d.frame",
        )
    if not pd.api.types.is_bool_dtype(tracks3d["valid"]):
        raise InputError(
            f"tracks3d column 'valid' must be bool ({COLUMN_MEANING['valid']}), "
            f"got {tracks3d['valid'].dtype}",
            key="tracks3d.valid",
        )


def displacement_intervals(
    tracks3d: pd.DataFrame, *, min_dt_days: float = 0.0, interval_frames: int = 1
) -> pd.DataFrame:
    """Intervals of ``interval_frames`` frames along each track -> DataFrame (no zones, LoD
    or outliers).

    ``interval_frames`` = 1: every frame to the next; n > 1: from the track's first frame in
    steps of n frames (a longer baseline: the same position noise over n times the time, so
    about n times less velocity noise; less temporal resolution), the last interval of a
    track ending at its last frame (n to 2n - 1 frames long, so that every frame is used).
    Both ends must be valid; frames in between are not used.

    Columns: track_id, batch, kind, name, t_start, t_end, dt_days, E, N, H (start), dx_m,
    dy_m, dz_m, d3d_m, v3d_m_per_day, vh_m_per_day, vz_m_per_day, azimuth_deg (clockwise
    from grid north, 0..360), plunge_deg (positive downward), sigma_m (sqrt(s0^2 + s1^2)),
    range_m (start), x_px, y_px (start reference px), interpolated / filled (bool: a
    position at either end was interpolated in time / filled from a second tracker, by the
    tracks' ``flags``; False without that column). Intervals shorter than ``min_dt_days``
    are dropped.
    """
    check_track_columns(tracks3d)
    t = tracks3d.sort_values(["track_id", "frame"], kind="stable").reset_index(drop=True)
    if not isinstance(t["time"].dtype, pd.DatetimeTZDtype):
        raise InputError(
            f"tracks3d column 'time' must be timezone-aware datetimes, got {t['time'].dtype}",
            key="tracks3d.time",
        )
    nxt = interval_ends(t, interval_frames)
    ok = (
        t["valid"].astype(bool)
        & nxt["valid"].fillna(False).astype(bool)
        & np.isfinite(t["E"])
        & np.isfinite(nxt["E"].astype(float))
    )
    a, b = t[ok], nxt[ok]
    dt = (b["time"] - a["time"]).dt.total_seconds().to_numpy() / SECONDS_PER_DAY
    dx = b["E"].to_numpy(float) - a["E"].to_numpy(float)
    dy = b["N"].to_numpy(float) - a["N"].to_numpy(float)
    dz = b["H"].to_numpy(float) - a["H"].to_numpy(float)
    dh = np.hypot(dx, dy)
    d3 = np.sqrt(dh**2 + dz**2)

    def col(name, default):
        return a[name].to_numpy() if name in a.columns else np.full(len(a), default)

    s0 = col("sigma_m", np.nan).astype(float)
    s1 = b["sigma_m"].to_numpy(float) if "sigma_m" in b.columns else np.full(len(a), np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = pd.DataFrame(
            {
                "track_id": a["track_id"].to_numpy(),
                "batch": col("batch", 0),
                "kind": col("kind", "grid"),
                "name": col("name", ""),
                "t_start": a["time"].array,
                "t_end": b["time"].array,
                "dt_days": dt,
                "E": a["E"].to_numpy(float),
                "N": a["N"].to_numpy(float),
                "H": a["H"].to_numpy(float),
                "dx_m": dx,
                "dy_m": dy,
                "dz_m": dz,
                "d3d_m": d3,
                "v3d_m_per_day": d3 / dt,
                "vh_m_per_day": dh / dt,
                "vz_m_per_day": dz / dt,
                "azimuth_deg": np.mod(np.degrees(np.arctan2(dx, dy)), 360.0),
                "plunge_deg": np.degrees(np.arctan2(-dz, dh)),
                "sigma_m": np.sqrt(s0**2 + s1**2),
                "range_m": col("range_m", np.nan).astype(float),
                "x_px": col("x", np.nan).astype(float),
                "y_px": col("y", np.nan).astype(float),
                "interpolated": either_end(a, b, FLAG_INTERPOLATED),
                "filled": either_end(a, b, FLAG_FILLED),
            }
        )
    keep = out["dt_days"] >= min_dt_days
    if (~keep).any():
        log.warning("%d intervals shorter than %.2f days dropped", int((~keep).sum()), min_dt_days)
    return out[keep].reset_index(drop=True)


def either_end(start: pd.DataFrame, end: pd.DataFrame, bit: int) -> np.ndarray:
    """(n,) bool: the tracking flag ``bit`` is set at the ``start`` or ``end`` row (n rows
    each, a ``flags`` column) of each interval; all False without that column."""
    if "flags" not in start.columns:
        return np.zeros(len(start), bool)
    fa = np.nan_to_num(start["flags"].to_numpy(float)).astype(np.int64)
    fb = np.nan_to_num(end["flags"].to_numpy(float)).astype(np.int64)
    return ((fa | fb) & bit) > 0


def interval_ends(t: pd.DataFrame, n: int) -> pd.DataFrame:
    """For each row of ``t`` (sorted by track_id, frame; columns track_id, frame, valid and
    the rest) the row that ends the interval starting there, same columns, not valid where
    no interval starts or that row is missing. n = 1: the
    next row. n > 1: intervals start at the track's first frame and every n frames after;
    each ends n frames later, the last one at the track's last frame (n to 2n - 1 frames;
    a track shorter than n frames has one interval). InputError when n < 1."""
    if int(n) < 1:
        raise InputError(
            f"interval_frames must be >= 1 (frames per velocity interval), got {n}",
            key="kinematics.interval_frames",
        )
    n = int(n)
    if n == 1:
        return t.groupby("track_id", sort=False).shift(-1)
    frame = t["frame"].to_numpy()
    g = t.groupby("track_id", sort=False)["frame"]
    first, last = g.transform("min").to_numpy(), g.transform("max").to_numpy()
    offset, length = frame - first, last - first
    n_intervals = np.maximum(1, length // n)
    starts = (offset % n == 0) & (offset // n < n_intervals) & (offset < length)
    end = np.where(offset // n == n_intervals - 1, last, frame + n)
    by_frame = t.drop_duplicates(["track_id", "frame"]).set_index(["track_id", "frame"])
    out = by_frame.reindex(pd.MultiIndex.from_arrays([t["track_id"].to_numpy(), end]))
    out = out.reset_index(drop=True)
    out["valid"] = out["valid"].fillna(False).astype(bool).to_numpy() & starts
    return out
