"""tracks3d.laz: LAS 1.4, CRS VLR, extra dimensions, interval velocities, GPS time."""

import laspy
import numpy as np
import pandas as pd
import pytest

from timelapse_velocity.export.laz import unix_to_adjusted_gps, write_tracks_laz

TZ = "Europe/Zurich"


def frames():
    times = pd.date_range("2022-06-06 12:00", periods=3, freq="7D", tz=TZ)
    t3 = pd.DataFrame(
        [
            dict(
                batch=1,
                track_id=tid,
                frame=f,
                time=t,
                E=2629000.0 + tid + 0.7 * f,
                N=1105000.0,
                H=2500.0 + 0.001 * f,
                sigma_m=0.03,
                valid=True,
            )
            for tid in (5, 6)
            for f, t in enumerate(times)
        ]
    )
    t3.loc[len(t3)] = dict(
        batch=1,
        track_id=7,
        frame=0,
        time=times[0],
        E=np.nan,
        N=0.0,
        H=0.0,
        sigma_m=0.03,
        valid=True,
    )  # not finite: dropped
    vel = pd.DataFrame(
        [
            dict(
                batch=1,
                track_id=tid,
                t_start=times[i],
                t_end=times[i + 1],
                v3d_m_per_day=0.1 * (i + 1) + tid,
                outlier=(i == 1),
            )
            for tid in (5, 6)
            for i in range(2)
        ]
    )
    return t3, vel


def test_laz_round_trip(tmp_path):
    t3, vel = frames()
    p = write_tracks_laz(tmp_path / "tracks3d.laz", t3, vel, crs="EPSG:2056")
    las = laspy.read(p)
    assert str(las.header.version) == "1.4" and las.header.point_format.id == 6
    assert las.header.parse_crs().to_epsg() == 2056
    names = set(las.point_format.extra_dimension_names)
    assert {"track_id", "time", "v3d_m_per_day", "batch", "frame"} <= names
    assert las.track_id.dtype == np.int32 and las.time.dtype == np.float64
    assert las.v3d_m_per_day.dtype == np.float32
    assert len(las.points) == 6
    order = np.lexsort((np.asarray(las.frame), np.asarray(las.track_id)))
    np.testing.assert_allclose(np.asarray(las.x)[order], t3.E.iloc[:6], atol=1e-3)
    # frame 0 -> interval 0, frame 1 -> interval 1 (boundary takes the later), frame 2 -> last
    exp = np.array([5.1, 5.2, 5.2, 6.1, 6.2, 6.2])
    np.testing.assert_allclose(np.asarray(las.v3d_m_per_day)[order], exp, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(las.outlier)[order], [0, 1, 1, 0, 1, 1])
    unix = (t3.time.iloc[0].tz_convert("UTC") - pd.Timestamp(0, tz="UTC")).total_seconds()
    assert np.asarray(las.time)[order][0] == pytest.approx(unix, abs=1e-6)
    assert np.asarray(las.batch).tolist() == [1] * 6


def test_adjusted_gps_time_known_value():
    # 2022-06-06T10:00:00Z: GPS - UTC = 18 s
    unix = pd.Timestamp("2022-06-06T10:00:00Z").timestamp()
    assert unix_to_adjusted_gps(np.array([unix]))[0] == pytest.approx(
        unix - 315964800 + 18 - 1e9, abs=1e-6
    )
    # 2016-06-01: 17 leap seconds
    unix = pd.Timestamp("2016-06-01T00:00:00Z").timestamp()
    assert unix_to_adjusted_gps(np.array([unix]))[0] == pytest.approx(
        unix - 315964800 + 17 - 1e9, abs=1e-6
    )


def test_missing_column_is_named(tmp_path):
    t3, vel = frames()
    with pytest.raises(ValueError, match="frame"):
        write_tracks_laz(tmp_path / "x.laz", t3.drop(columns="frame"), vel)


def test_interval_velocity_picks_each_rows_interval():
    """Per row the interval of its own (batch, track) that contains its time: the later one
    at a shared frame time, the first one within 1 ms before its start, none after the end."""
    from timelapse_velocity.export.laz import interval_velocity

    t0 = pd.Timestamp("2022-07-01 12:00", tz="UTC")
    day = pd.Timedelta(days=1)
    vel = pd.DataFrame(
        {
            "batch": [0, 0, 1, 0],
            "track_id": [5, 5, 5, 6],
            "t_start": [t0, t0 + 7 * day, t0, t0],
            "t_end": [t0 + 7 * day, t0 + 14 * day, t0 + 7 * day, t0 + 7 * day],
            "v3d_m_per_day": [0.1, 0.2, 0.3, 0.4],
            "outlier": [False, True, False, False],
        }
    )
    rows = pd.DataFrame(
        {
            "batch": [0, 0, 0, 0, 1, 0, 0],
            "track_id": [5, 5, 5, 5, 5, 6, 6],
            "time": [
                t0 - pd.Timedelta(microseconds=500),  # within 1 ms before the start
                t0 + 7 * day,  # shared frame: the interval that starts there
                t0 + 14 * day,  # the last frame
                t0 + 15 * day,  # after the last interval
                t0 + 3 * day,  # another batch, same track id
                t0 + 2 * day,
                t0 - pd.Timedelta(seconds=1),  # before its only interval: none
            ],
        }
    )
    v3d, out = interval_velocity(rows, vel)
    np.testing.assert_array_equal(v3d, [0.1, 0.2, 0.2, np.nan, 0.3, 0.4, np.nan])
    np.testing.assert_array_equal(out, [0, 1, 1, 0, 0, 0, 0])
