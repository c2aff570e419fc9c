"""A tilted, textured plane seen by a known camera, shared by the render and back-projection
tests: every ray's hit is known analytically (LV95-like coordinates, metres)."""

from __future__ import annotations

import numpy as np

from timelapse_velocity.camera import Camera
from timelapse_velocity.pointcloud import PointCloud

E0, N0 = 2600000.0, 1200000.0
#: H = H0 + SLOPE_N (N - N0) + SLOPE_E (E - E0): 10 % to the north, 5 % to the east
SLOPE_E, SLOPE_N, H0 = 0.05, 0.1, 1000.0


def plane_h(e, n):
    """Height (m) of the plane at (E, N)."""
    return H0 + SLOPE_N * (n - N0) + SLOPE_E * (e - E0)


def texture(e, n, rgb: bool = True) -> np.ndarray:
    """The plane's colour at (E, N): (N, 3) uint8 RGB, or (N,) uint8 grey."""
    g = 128 + 100 * np.sin(e / 4.0) * np.cos(n / 6.0)
    if not rgb:
        return g.astype(np.uint8)
    return np.column_stack([g, 255 - g, np.full_like(g, 90)]).astype(np.uint8)


def plane_cloud(spacing=0.6, seed=0, n_range=(80.0, 500.0), hole=None, rgb=True) -> PointCloud:
    """Jittered grid on the plane, a wedge in front of the camera; ``hole`` = (E, N, radius)
    removes a disc of points."""
    rng = np.random.default_rng(seed)
    ee, nn = np.meshgrid(np.arange(-320, 320, spacing), np.arange(*n_range, spacing))
    keep = np.abs(ee) < 0.6 * nn + 10
    ee = ee[keep] + rng.uniform(-spacing / 2, spacing / 2, keep.sum()) + E0
    nn = nn[keep] + rng.uniform(-spacing / 2, spacing / 2, keep.sum()) + N0
    if hole is not None:
        out = np.hypot(ee - hole[0], nn - hole[1]) > hole[2]
        ee, nn = ee[out], nn[out]
    return PointCloud(np.column_stack([ee, nn, plane_h(ee, nn)]), texture(ee, nn, rgb))


def plane_camera() -> Camera:
    """200 x 150 px, 100 m above the plane's origin, looking north and 20 deg down, mild
    barrel distortion."""
    return Camera.from_pose(
        200,
        150,
        (E0, N0, 1100.0),
        0.0,
        -20.0,
        0.0,
        focal_px=200.0,
        dist=[-0.05, 0.01, 0.0, 0.0, 0.0],
    )
