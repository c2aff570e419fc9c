"""Image-plane velocities: pixel tracks -> per-interval velocities in reference-frame pixels
per day (px/day), for runs without geometry (no point cloud, no DEM).

Positions are the stabilised, shift-corrected reference-frame pixels of tracks.parquet
(x = column, y = row, y down). A velocity is the displacement between consecutive frames of
a track (or ``interval_frames`` apart, :func:`.displacements.interval_ends`) divided by
their time difference; both ends must be valid.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .displacements import either_end, interval_ends
from .errors import require_columns
from .tracking.base import FLAG_FILLED, FLAG_INTERPOLATED

SECONDS_PER_DAY = 86_400.0
COLUMNS = ("track_id", "batch", "kind", "name", "frame", "time", "x", "y", "valid")


def pixel_velocities(tracks: pd.DataFrame, interval_frames: int = 1) -> pd.DataFrame:
    """tracks.parquet rows -> one row per track and interval (consecutive frames, or
    ``interval_frames`` apart: from each track's first frame every n frames, the last
    interval ending at its last frame).

    Columns: track_id, batch, kind, name, image_zone, t_start, t_end (tz-aware), dt_days,
    x_px, y_px (start, reference-frame px), dx_px, dy_px (px), d_px, v_px_per_day,
    vx_px_per_day, vy_px_per_day (y down), direction_deg (image direction of motion,
    clockwise from image up, 0..360), interpolated / filled (bool: a position at either end
    interpolated in time / filled from a second tracker; False without a ``flags`` column).
    """
    require_columns(tracks, COLUMNS, "tracks")
    t = tracks.sort_values(["track_id", "frame"], kind="stable").reset_index(drop=True)
    nxt = interval_ends(t, interval_frames)
    ok = (t["valid"].astype(bool) & nxt["valid"].fillna(False).astype(bool)).to_numpy()
    a, b = t[ok], nxt[ok]
    dt = (b["time"] - a["time"]).dt.total_seconds().to_numpy() / SECONDS_PER_DAY
    dx = b["x"].to_numpy(float) - a["x"].to_numpy(float)
    dy = b["y"].to_numpy(float) - a["y"].to_numpy(float)
    d = np.hypot(dx, dy)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = pd.DataFrame(
            {
                "track_id": a["track_id"].to_numpy(),
                "batch": a["batch"].to_numpy(),
                "kind": a["kind"].to_numpy(),
                "name": a["name"].to_numpy(),
                "image_zone": (
                    a["image_zone"].to_numpy() if "image_zone" in a else np.full(len(a), "", object)
                ),
                "t_start": a["time"].to_numpy(),
                "t_end": b["time"].to_numpy(),
                "dt_days": dt,
                "x_px": a["x"].to_numpy(float),
                "y_px": a["y"].to_numpy(float),
                "dx_px": dx,
                "dy_px": dy,
                "d_px": d,
                "v_px_per_day": d / dt,
                "vx_px_per_day": dx / dt,
                "vy_px_per_day": dy / dt,
                "direction_deg": np.mod(np.degrees(np.arctan2(dx, -dy)), 360.0),
                "interpolated": either_end(a, b, FLAG_INTERPOLATED),
                "filled": either_end(a, b, FLAG_FILLED),
            }
        )
    tz = t["time"].dt.tz
    for c in ("t_start", "t_end"):
        out[c] = pd.to_datetime(out[c], utc=True).dt.tz_convert(tz)
    return out[out["dt_days"] > 0].reset_index(drop=True)
