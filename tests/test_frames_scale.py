"""Archive scale: 50,000 image names scanned, time-stamped and scheduled without decoding."""

from __future__ import annotations

import datetime as dt
import os
import time

import numpy as np
import pandas as pd
import pytest

from timelapse_velocity.frames import list_images, scan_times, select_schedule

FMT = "m%y%m%d%H%M%S"
T0 = dt.datetime(2015, 1, 1, 0, 5, 3)


def _names(n: int) -> list[str]:
    """Hourly-ish names over ~10 years with millisecond suffixes (like the Grabengufer cam)."""
    return [
        (T0 + dt.timedelta(minutes=105 * i)).strftime(FMT) + f"{i % 1000:03d}.jpg" for i in range(n)
    ]


def test_fast_scan_matches_the_per_file_parser_on_tricky_names(tmp_path):
    import zoneinfo

    from timelapse_velocity.frames import localize, parse_filename_time

    names = [
        "m220606170502705",
        "m220327023000",
        "m221030023000123",
        "m220606170502",
        "m2206061705",
        "IMG_0001",
        "m22060617050x",
    ]
    df = scan_times(
        [tmp_path / f"{n}.jpg" for n in names],
        timestamp="filename",
        fmt=FMT,
        timezone="Europe/Zurich",
    )
    tz = zoneinfo.ZoneInfo("Europe/Zurich")
    for n, t, reason in zip(names, df["time"], df["reason"]):
        try:
            want, note = localize(parse_filename_time(n, FMT), tz)
        except ValueError:
            assert pd.isna(t) and reason.startswith("timestamp not parsed")
            continue
        assert t == want and reason == note, n
    assert df.loc[1, "reason"].startswith("non-existent") and df.loc[2, "reason"].startswith(
        "ambiguous"
    )


@pytest.mark.slow
def test_scanning_50000_files_with_timestamps_takes_under_10_s(tmp_path):
    n = 50_000
    names = _names(n)
    for name in names:
        os.close(os.open(tmp_path / name, os.O_CREAT | os.O_WRONLY, 0o644))
    t0 = time.perf_counter()
    paths = list_images(tmp_path, "*.jpg")
    df = scan_times(paths, timestamp="filename", fmt=FMT, timezone="Europe/Zurich")
    sel = select_schedule(df["time"], every=dt.timedelta(days=7), time_of_day=dt.time(12, 0))
    elapsed = time.perf_counter() - t0
    assert elapsed <= 10.0, f"scan of {n} files took {elapsed:.1f} s"
    assert len(df) == n and df["time"].notna().all()
    # spot check against the generating clock (local Zurich time, ms suffix)
    k = 12_345
    want = pd.Timestamp(
        T0 + dt.timedelta(minutes=105 * k, milliseconds=k % 1000), tz="Europe/Zurich"
    )
    assert df["time"].iloc[k] == want
    # weekly schedule over ~10 years: one frame per 7-day period, each near 12:00
    weeks = (df["time"].max() - df["time"].min()) / pd.Timedelta(days=7)
    assert abs(int(sel.sum()) - np.ceil(weeks)) <= 1
    tod = df.loc[sel, "time"].dt.hour + df.loc[sel, "time"].dt.minute / 60
    assert (np.abs(tod - 12) <= 1.0).mean() > 0.95  # frames every 105 min: within +-53 min
