"""The track stage's batch helpers: camera motion from stabilisation, background decoding."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from timelapse_velocity.errors import InputError
from timelapse_velocity.stabilize import apply_homography
from timelapse_velocity.tracking_stage import DecodedFrames, camera_motion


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
    frames = DecodedFrames(paths)
    try:
        assert len(frames) == 4
        for i, p in enumerate(paths):
            np.testing.assert_array_equal(frames[i], cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
        assert [f.shape for f in frames[1:3]] == [(48, 64)] * 2
    finally:
        frames.close()
    paths[2].write_bytes(paths[2].read_bytes()[:200])          # truncated JPEG
    frames = DecodedFrames(paths)
    try:
        assert frames[1].shape == (48, 64)
        with pytest.raises(InputError, match="f2.jpg"):
            frames[2]
    finally:
        frames.close()
