"""The track stage's batch helpers: camera motion from stabilisation, background decoding."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from timelapse_velocity.errors import InputError
from timelapse_velocity.frame_source import FrameSource
from timelapse_velocity.stabilize import apply_homography
from timelapse_velocity.tracking_stage import camera_motion


def _translation(dx, dy):
    h = np.eye(3)
    h[:2, 2] = dx, dy
    return h


def test_camera_motion_maps_frame0_pixels_into_each_frame():
    # raw -> reference homographies: frame s is shifted by (3 s, -2 s) against the reference,
    # so a raw frame-0 pixel lies 3 s, -2 s further in raw frame s; frame 2 unstabilised
    H = np.stack([np.linalg.inv(_translation(3.0 * s, -2.0 * s)) for s in range(4)])
    ok = np.array([True, True, False, True])
    M = camera_motion(H, ok)
    p = np.array([[100.0, 50.0], [7.5, 300.25]])
    np.testing.assert_allclose(apply_homography(M[0], p), p, atol=1e-9)
    np.testing.assert_allclose(apply_homography(M[1], p), p + [3.0, -2.0], atol=1e-9)
    np.testing.assert_allclose(apply_homography(M[2], p), p + [3.0, -2.0], atol=1e-9)  # frame 1's
    np.testing.assert_allclose(apply_homography(M[3], p), p + [9.0, -6.0], atol=1e-9)
    # first frame not stabilised: nothing is known, identity throughout
    first_bad = np.array([False, True, True, True])
    np.testing.assert_allclose(camera_motion(H, first_bad), np.repeat(np.eye(3)[None], 4, axis=0))


def test_decoded_frames_in_order_and_bad_file_named(tmp_path: Path):
    rng = np.random.default_rng(0)
    paths = []
    for i in range(4):
        img = rng.integers(0, 255, (48, 64), dtype=np.uint8)
        path = tmp_path / f"f{i}.jpg"
        cv2.imwrite(str(path), img)
        paths.append(path)
    frames = FrameSource(paths)
    try:
        assert len(frames) == 4
        for i, p in enumerate(paths):
            np.testing.assert_array_equal(frames[i], cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
        assert [f.shape for f in frames[1:3]] == [(48, 64)] * 2
    finally:
        frames.close()
    paths[2].write_bytes(paths[2].read_bytes()[:200])  # truncated JPEG
    frames = FrameSource(paths)
    try:
        assert frames[1].shape == (48, 64)
        with pytest.raises(InputError, match="f2.jpg"):
            frames[2]
    finally:
        frames.close()


def test_consecutive_batches_decode_their_common_frame_once(tmp_path: Path, monkeypatch):
    import os

    import timelapse_velocity.frame_source as source
    import timelapse_velocity.frames as frames_module

    rng = np.random.default_rng(1)
    paths = []
    for i in range(5):
        path = tmp_path / f"g{i}.jpg"
        cv2.imwrite(str(path), rng.integers(0, 255, (40, 56), dtype=np.uint8))
        paths.append(path)
    decoded = []
    real = frames_module.read_image

    def counting(path, **kw):
        decoded.append(Path(path).name)
        return real(path, **kw)

    monkeypatch.setattr(frames_module, "read_image", counting)

    def fresh():
        """A new process's state: no frame kept."""
        monkeypatch.setattr(source, "BOUNDARY", source.BoundaryFrames())
        decoded.clear()

    def run(batch):
        frames = FrameSource(batch)
        try:
            return [frames[i] for i in range(len(batch))]
        finally:
            frames.close()

    # batches 0-2 and 2-4 (overlap 1), in either order: frame 2 is decoded once
    fresh()
    first, second = run(paths[:3]), run(paths[2:])
    assert sorted(decoded) == [f"g{i}.jpg" for i in range(5)]
    for got, p in zip(first + second, paths[:3] + paths[2:]):
        np.testing.assert_array_equal(got, cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
    fresh()
    run(paths[2:]), run(paths[:3])
    assert sorted(decoded) == [f"g{i}.jpg" for i in range(5)]
    # a file rewritten in between is decoded again (the kept frame is for the old file)
    fresh()
    run(paths[:3])
    cv2.imwrite(str(paths[2]), rng.integers(0, 255, (40, 56), dtype=np.uint8))
    os.utime(paths[2], ns=(os.stat(paths[2]).st_atime_ns, os.stat(paths[2]).st_mtime_ns + 10**9))
    again = run(paths[2:])
    assert decoded.count("g2.jpg") == 2
    np.testing.assert_array_equal(again[0], cv2.imread(str(paths[2]), cv2.IMREAD_GRAYSCALE))
