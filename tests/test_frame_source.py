"""ReadAhead: the read-ahead behind FrameSource and the KLT tracker's pyramids."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from timelapse_velocity.frame_source import FrameSource, ReadAhead


def _counting(delay: float = 0.0):
    made, lock = [], threading.Lock()

    def produce(i):
        time.sleep(delay)
        with lock:
            made.append(i)
        return i * 10

    return produce, made


def test_one_ahead_prepares_the_next_item_once():
    produce, made = _counting()
    ra = ReadAhead(produce, 4, ahead=1)
    try:
        assert made == []  # nothing before the first ask
        assert ra[0] == 0 and ra[1] == 10 and ra[1] == 10
        assert ra[2] == 20 and 3 in ra.pending  # 3 started ahead of 2
        ra.keep({2})
        assert set(ra.ready) == {2}
        assert ra[-1] == 30 and len(ra) == 4
        assert sorted(made) == [0, 1, 2, 3]  # each made once
        with pytest.raises(IndexError):
            ra[4]
    finally:
        ra.close()


def test_all_ahead_and_without_background():
    produce, made = _counting()
    ra = ReadAhead(produce, 3, ahead=None)
    assert [ra[i] for i in range(3)] == [0, 10, 20]
    ra.close()
    produce, made = _counting()
    ra = ReadAhead(produce, 3, ahead=1, background=False)
    assert ra[1] == 10 and made == [1]


def test_an_item_asked_for_in_two_threads_is_made_once():
    produce, made = _counting(delay=0.05)
    ra = ReadAhead(produce, 2, ahead=None)
    got = []
    threads = [threading.Thread(target=lambda: got.append(ra[1])) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ra.close()
    assert got == [10] * 4 and sorted(made) == [0, 1]


def test_frame_source_takes_arrays_as_grey_frames():
    rgb = np.zeros((6, 8, 3), np.uint8)
    rgb[..., 1] = 200
    frames = FrameSource([rgb, np.full((6, 8), 300.0)])
    try:
        assert frames[0].dtype == np.uint8 and frames[0].shape == (6, 8)
        assert frames[1].max() == 255 and [f.shape for f in frames] == [(6, 8)] * 2
    finally:
        frames.close()
