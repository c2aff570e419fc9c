"""Frame discovery: timestamps from names, DST, schedules, and skipped bad files."""

from __future__ import annotations

import datetime as dt
import zoneinfo

import cv2
import numpy as np
import pandas as pd
import pytest

from timelapse_velocity.config import ImagesSection
from timelapse_velocity.errors import InputError
from timelapse_velocity.frames import (
    discover_frames,
    localize,
    parse_filename_time,
    scan_times,
    select_schedule,
)

ZRH = zoneinfo.ZoneInfo("Europe/Zurich")


def test_filename_time_with_trailing_milliseconds():
    t = parse_filename_time("m220606170502705", "m%y%m%d%H%M%S")
    assert t == dt.datetime(2022, 6, 6, 17, 5, 2, 705000)


def test_filename_time_rejects_garbage():
    with pytest.raises(ValueError):
        parse_filename_time("IMG_0001", "m%y%m%d%H%M%S")


def test_localize_summer_and_winter_offsets():
    s, _ = localize(dt.datetime(2022, 6, 6, 17, 5), ZRH)
    w, _ = localize(dt.datetime(2022, 12, 6, 17, 5), ZRH)
    assert s.utcoffset() == dt.timedelta(hours=2) and w.utcoffset() == dt.timedelta(hours=1)
    assert s.tz_convert("UTC").hour == 15 and w.tz_convert("UTC").hour == 16


def test_localize_flags_dst_gap_and_ambiguity():
    _, note_gap = localize(dt.datetime(2022, 3, 27, 2, 30), ZRH)
    _, note_amb = localize(dt.datetime(2022, 10, 30, 2, 30), ZRH)
    assert "DST gap" in note_gap and "ambiguous" in note_amb


def test_dst_change_inside_series_keeps_true_elapsed_time(tmp_path):
    # noon local before and after the October change: 7 days + 1 hour of real time
    names = ["m221027120000000.jpg", "m221103120000000.jpg"]
    for n in names:
        (tmp_path / n).write_bytes(b"")
    df = scan_times(
        sorted(tmp_path.iterdir()),
        timestamp="filename",
        fmt="m%y%m%d%H%M%S",
        timezone="Europe/Zurich",
    )
    elapsed = (df["time"].iloc[1] - df["time"].iloc[0]).total_seconds() / 3600
    assert elapsed == pytest.approx(7 * 24 + 1)


def test_unparseable_format_names_file_and_key(tmp_path):
    (tmp_path / "IMG_0001.jpg").write_bytes(b"")
    with pytest.raises(InputError, match=r"IMG_0001.jpg \[images.filename_time_format\]"):
        scan_times(
            [tmp_path / "IMG_0001.jpg"],
            timestamp="filename",
            fmt="m%y%m%d%H%M%S",
            timezone="Europe/Zurich",
        )


def test_schedule_one_per_week_closest_to_noon():
    base = pd.Timestamp("2022-06-06", tz="Europe/Zurich")
    times = pd.Series(
        [base + pd.Timedelta(days=d, hours=h) for d in range(14) for h in (8, 11, 15)]
    )
    sel = select_schedule(times, every=dt.timedelta(days=7), time_of_day=dt.time(12, 0))
    picked = times[sel]
    assert len(picked) == 2
    assert all(t.hour == 11 for t in picked)
    assert (picked.iloc[1] - picked.iloc[0]).days == 7


def test_schedule_start_end_inclusive():
    base = pd.Timestamp("2022-06-06 12:00", tz="Europe/Zurich")
    times = pd.Series([base + pd.Timedelta(days=d) for d in range(10)])
    sel = select_schedule(
        times,
        every=None,
        time_of_day=None,
        start=dt.datetime(2022, 6, 7),
        end=dt.datetime(2022, 6, 9, 23, 59, 59),
    )
    assert sel.sum() == 3


def _jpeg(path, w=64, h=48, seed=0):
    img = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    cv2.imwrite(str(path), img)


def test_bad_files_are_skipped_with_reasons(tmp_path):
    _jpeg(tmp_path / "m220606120000000.jpg")
    _jpeg(tmp_path / "m220613120000000.jpg", seed=1)
    (tmp_path / "m220620120000000.jpg").write_bytes(b"")  # zero bytes
    good = (tmp_path / "m220613120000000.jpg").read_bytes()
    (tmp_path / "m220627120000000.jpg").write_bytes(good[: len(good) // 2])  # truncated
    (tmp_path / "m220704120000000.jpg").write_text("not an image")
    _jpeg(tmp_path / "m220711120000000.jpg", w=80, seed=2)  # other size
    (tmp_path / "holiday.jpg").write_bytes(good)  # unparseable name
    df = discover_frames(ImagesSection(dir=tmp_path))
    reasons = dict(zip(df["stem"], df["reason"]))
    assert list(df.loc[df["frame"] >= 0, "stem"]) == ["m220606120000000", "m220613120000000"]
    assert "0 bytes" in reasons["m220620120000000"]
    assert "truncated" in reasons["m220627120000000"]
    assert "not a readable image" in reasons["m220704120000000"]
    assert "differs" in reasons["m220711120000000"]
    assert "timestamp" in reasons["holiday"]


def test_duplicate_timestamps_keep_first(tmp_path):
    _jpeg(tmp_path / "m220606120000000.jpg")
    _jpeg(tmp_path / "m220606120000000_copy.jpg")  # same time via trailing text? not digits
    _jpeg(tmp_path / "m2206061200000.jpg")  # same instant, no milliseconds
    df = discover_frames(ImagesSection(dir=tmp_path))
    dup = df[df["reason"].str.contains("duplicate")]
    assert len(dup) == 1
    assert (df["frame"] >= 0).sum() == 1


def test_fog_frames_of_the_sample_are_flagged(sample_dir):
    import pandas as pd

    df = discover_frames(ImagesSection(dir=sample_dir / "images"))
    truth = pd.read_csv(sample_dir / "truth" / "frames.csv")
    foggy = set(truth.loc[truth["fog"] > 0.5, "file"].map(lambda f: f.rsplit(".", 1)[0]))
    assert foggy, "the sample has fog frames"
    assert set(df.loc[df["fog"], "stem"]) == foggy
