"""The cameras the ``[camera]`` section describes: the approximate pose that seeds
registration, and a known camera file (``camera.file``) that replaces it."""

from __future__ import annotations

import json

import numpy as np

from .camera import Camera
from .crs import transform_xyz
from .errors import InputError


def approximate_camera(project, width: int, height: int) -> Camera:
    """The camera of ``[camera]`` position, angles and focal length (position moved into
    the project CRS) for ``width`` x ``height`` px images."""
    c = project.camera
    pos = np.asarray(c.position, float)
    if c.crs is not None and c.crs != project.project.crs:
        pos = transform_xyz(pos[None], c.crs, project.project.crs)[0]
    cx, cy = c.principal_point if c.principal_point else (None, None)
    return Camera.from_pose(
        width,
        height,
        pos,
        c.azimuth_deg,
        c.pitch_deg,
        c.roll_deg,
        focal_px=c.focal_pixels(),
        cx=cx,
        cy=cy,
        dist=c.distortion_coefficients,
    )


def given_camera(project, width: int, height: int) -> tuple[Camera, dict]:
    """The known camera of ``[camera] file`` (camera.json: width, height, K, dist, R, C in
    the project CRS, optional quality keys) -> (Camera, the file's other keys). InputError
    naming the file when it is unreadable, not a camera, in another CRS or of another image
    size than the ``width`` x ``height`` px images."""
    path = project.camera.file
    cam = Camera.load_json(path)
    meta = {k: v for k, v in json.loads(path.read_text()).items() if k not in cam.to_dict()}
    ortho = np.abs(cam.R @ cam.R.T - np.eye(3)).max()
    if (
        not (
            np.isfinite(cam.K).all()
            and np.isfinite(cam.R).all()
            and np.isfinite(cam.C).all()
            and np.isfinite(cam.dist).all()
        )
        or ortho > 1e-6
        or np.linalg.det(cam.R) < 0
    ):
        raise InputError(
            "expected finite K, dist, C and a rotation matrix R (orthonormal, det +1)",
            path=path,
            key="camera.file",
        )
    if cam.K[0, 0] <= 0 or cam.K[1, 1] <= 0:
        raise InputError(
            f"expected positive focal lengths in K, got {cam.K[0, 0]:g}, {cam.K[1, 1]:g}",
            path=path,
            key="camera.file",
        )
    if (cam.width, cam.height) != (int(width), int(height)):
        raise InputError(
            f"the camera is for {cam.width}x{cam.height} px images, the images "
            f"are {width}x{height} px; expected a camera of the images' size",
            path=path,
            key="camera.file",
        )
    crs = meta.get("crs")
    if crs and crs != project.project.crs:
        raise InputError(
            f"the camera is in {crs}, the project in {project.project.crs}; "
            "expected a camera in the project CRS",
            path=path,
            key="camera.file",
        )
    return cam, meta
