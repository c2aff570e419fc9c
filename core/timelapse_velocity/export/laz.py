"""``tracks3d.laz``: the back-projected 3D track positions, one point per track per frame.

LAS 1.4, point format 6, WKT CRS VLR (project CRS), scale 1 mm. Standard fields:
X, Y, Z = E, N, H (metres, project CRS); ``gps_time`` = Adjusted Standard GPS Time
(GPS seconds - 1e9, global-encoding bit 0 set). Extra dimensions:

- ``track_id`` int32, ``batch`` int32, ``frame`` int32 (frame index of the sequence);
- ``time`` float64: the frame time as Unix seconds (UTC, since 1970-01-01, no leap seconds);
- ``v3d_m_per_day`` float32: 3D velocity (m/day) of the track's interval that contains the
  frame time (interval [t_start, t_end]; the frame at a shared boundary takes the later
  interval, the last frame the last one); NaN where no interval covers it;
- ``outlier`` uint8 (1 = that interval was flagged an outlier), ``sigma_m`` float32
  (expected 3D error, m; NaN when unknown).

Only valid rows with finite E, N, H are written.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pyproj

from ..displacements import usable_positions
from ..errors import InputError
from ..io_utils import atomic_path

GPS_EPOCH_UNIX = 315964800.0  # 1980-01-06T00:00:00Z
#: Unix times at which GPS - UTC grew by one second (leap seconds since 1980).
_LEAPS = pd.to_datetime(
    [
        "1981-07-01",
        "1982-07-01",
        "1983-07-01",
        "1985-07-01",
        "1988-01-01",
        "1990-01-01",
        "1991-01-01",
        "1992-07-01",
        "1993-07-01",
        "1994-07-01",
        "1996-01-01",
        "1997-07-01",
        "1999-01-01",
        "2006-01-01",
        "2009-01-01",
        "2012-07-01",
        "2015-07-01",
        "2017-01-01",
    ],
    utc=True,
)
_LEAPS = ((_LEAPS - pd.Timestamp("1970-01-01", tz="UTC")) / pd.Timedelta(seconds=1)).to_numpy(float)


def unix_to_adjusted_gps(unix_s: np.ndarray) -> np.ndarray:
    """Unix seconds (UTC) -> Adjusted Standard GPS Time (GPS seconds - 1e9), leap-second aware."""
    unix_s = np.asarray(unix_s, dtype=float)
    leaps = np.searchsorted(_LEAPS, unix_s, side="right")
    return unix_s - GPS_EPOCH_UNIX + leaps - 1e9


def _unix_seconds(times: pd.Series) -> np.ndarray:
    t = pd.to_datetime(times)
    if t.dt.tz is None:
        raise InputError(
            "column 'time' holds naive datetimes; expected timezone-aware times",
            key="tracks3d.time",
        )
    utc = t.dt.tz_convert("UTC")
    return ((utc - pd.Timestamp("1970-01-01", tz="UTC")) / pd.Timedelta(seconds=1)).to_numpy(float)


def interval_velocity(tracks3d: pd.DataFrame, velocities: pd.DataFrame | None):
    """Per tracks3d row: (v3d_m_per_day, outlier) of its track's interval containing its
    time (the latest one starting at or before it; within 1 ms of an interval's ends)."""
    n = len(tracks3d)
    v3d = np.full(n, np.nan)
    out = np.zeros(n, dtype=np.uint8)
    if velocities is None or velocities.empty or n == 0:
        return v3d, out
    keys = ["batch", "track_id"] if "batch" in velocities and "batch" in tracks3d else ["track_id"]
    rows = tracks3d[keys].assign(_t=_unix_seconds(tracks3d["time"]), _row=np.arange(n))
    vel = velocities[keys].assign(
        _ts=_unix_seconds(velocities["t_start"]),
        _te=_unix_seconds(velocities["t_end"]),
        _v=velocities["v3d_m_per_day"].to_numpy(float),
        _out=(
            velocities["outlier"].fillna(False).astype(bool).to_numpy()
            if "outlier" in velocities
            else np.zeros(len(velocities), bool)
        ),
    )
    rows = rows[np.isfinite(rows["_t"].to_numpy(float))]  # no time: no interval
    rows = rows.astype({k: np.int64 for k in keys}).sort_values("_t", kind="stable")
    vel = vel[np.isfinite(vel["_ts"].to_numpy(float))]
    vel = vel.astype({k: np.int64 for k in keys}).sort_values("_ts", kind="stable")
    hit = pd.merge_asof(rows, vel, left_on="_t", right_on="_ts", by=keys, direction="backward")
    # a time just before its track's first interval (within 1 ms) belongs to that interval
    first = pd.merge_asof(rows, vel, left_on="_t", right_on="_ts", by=keys, direction="forward")
    use_first = hit["_ts"].isna().to_numpy()
    for c in ("_ts", "_te", "_v", "_out"):
        hit[c] = np.where(use_first, first[c].to_numpy(), hit[c].to_numpy())
    t = hit["_t"].to_numpy(float)
    inside = (t >= hit["_ts"].to_numpy(float) - 1e-3) & (t <= hit["_te"].to_numpy(float) + 1e-3)
    idx = hit["_row"].to_numpy()[inside]
    v3d[idx] = hit["_v"].to_numpy(float)[inside]
    out[idx] = hit["_out"].to_numpy()[inside].astype(bool)
    return v3d, out


def write_tracks_laz(
    path, tracks3d: pd.DataFrame, velocities: pd.DataFrame | None = None, *, crs: str = "EPSG:2056"
) -> Path:
    """Write the 3D track points to ``path`` (.laz compressed, .las plain), atomically."""
    import laspy

    path = Path(path)
    t = usable_positions(tracks3d, path=path).reset_index(drop=True)
    v3d, outl = interval_velocity(t, velocities)
    unix = _unix_seconds(t["time"]) if len(t) else np.zeros(0)

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.global_encoding.gps_time_type = laspy.header.GpsTimeType.STANDARD
    if len(t):  # creation date from the data (the last frame), not the clock: reproducible
        last = pd.to_datetime(t["time"]).max()
        header.creation_date = last.tz_convert("UTC").date() if last.tzinfo else last.date()
    header.add_extra_dims(
        [
            laspy.ExtraBytesParams(name="track_id", type=np.int32, description="track id"),
            laspy.ExtraBytesParams(name="batch", type=np.int32, description="batch index"),
            laspy.ExtraBytesParams(name="frame", type=np.int32, description="frame index"),
            laspy.ExtraBytesParams(name="time", type=np.float64, description="unix s UTC"),
            laspy.ExtraBytesParams(name="v3d_m_per_day", type=np.float32, description="m/day"),
            laspy.ExtraBytesParams(name="outlier", type=np.uint8, description="1=outlier"),
            laspy.ExtraBytesParams(name="sigma_m", type=np.float32, description="3D error m"),
        ]
    )
    xyz = t[["E", "N", "H"]].to_numpy(float)
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.floor(xyz.min(axis=0)) if len(xyz) else np.zeros(3)
    try:
        header.add_crs(pyproj.CRS.from_user_input(crs))
    except pyproj.exceptions.CRSError as exc:
        raise InputError(f"unknown CRS {crs!r}: {exc}", path=path, key="project.crs") from exc
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.gps_time = unix_to_adjusted_gps(unix)
    las.track_id = t["track_id"].to_numpy(np.int32)
    las.batch = t["batch"].to_numpy(np.int32)
    las.frame = t["frame"].to_numpy(np.int32)
    las.time = unix
    las.v3d_m_per_day = v3d.astype(np.float32)
    las.outlier = outl
    las.sigma_m = (
        t["sigma_m"].to_numpy(float) if "sigma_m" in t else np.full(len(t), np.nan)
    ).astype(np.float32)
    with atomic_path(path) as tmp:
        las.write(str(tmp))
    return path
