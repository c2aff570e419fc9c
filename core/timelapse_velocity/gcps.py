"""Ground control points (``registration.gcps``): image pixels with known coordinates,
used to seed the registration with a resected camera."""

from __future__ import annotations

import numpy as np
import pandas as pd

from .camera import Camera
from .crs import transform_xyz
from .errors import require_columns
from .resection import resect


def read_gcps(path, *, crs: str | None, project_crs: str) -> tuple[np.ndarray, np.ndarray]:
    """A GCP table (CSV: id, x_px, y_px, E, N, H) -> (xy (N, 2) reference px, xyz (N, 3) m
    in the project CRS, moved from ``crs`` when that differs)."""
    g = pd.read_csv(path)
    need = ["x_px", "y_px", "E", "N", "H"]
    require_columns(g, need, "GCP table", key="registration.gcps", path=path)
    xyz = g[["E", "N", "H"]].to_numpy(float)
    if crs and crs != project_crs:
        xyz = transform_xyz(xyz, crs, project_crs)
    return g[["x_px", "y_px"]].to_numpy(float), xyz


def camera_from_gcps(path, approx: Camera, *, crs: str | None, project_crs: str) -> Camera:
    """The camera resected from the GCPs of ``path``, starting at ``approx``."""
    xy, xyz = read_gcps(path, crs=crs, project_crs=project_crs)
    return resect(xy, xyz, approx, width=approx.width, height=approx.height).camera
