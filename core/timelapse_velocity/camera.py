"""Camera model: pinhole + OpenCV distortion, pose as R (world->camera) and centre C.

Conventions (docs/ARCHITECTURE.md §3):
- World: project CRS, x = E (m), y = N (m), z = H (m, up).
- Camera frame (OpenCV): x right, y down, z forward (optical axis).
- ``R`` maps world vectors to camera vectors: ``X_cam = R @ (X_world - C)``.
- ``azimuth_deg``: viewing direction clockwise from grid north; ``pitch_deg``: optical axis
  above the horizontal (negative looks down); ``roll_deg``: rotation about the optical axis,
  positive clockwise as seen from behind the camera.
- Pixels ``(x, y)`` = (column, row), origin at the centre of the top-left pixel.
- Distortion: OpenCV ``(k1, k2, p1, p2, k3)``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError
from .io_utils import atomic_write_text, json_default

DIST_NAMES = ("k1", "k2", "p1", "p2", "k3")


def rotation_from_angles(azimuth_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """World->camera rotation (3, 3) from azimuth / pitch / roll in degrees."""
    a, p, r = (math.radians(v) for v in (azimuth_deg, pitch_deg, roll_deg))
    forward = np.array([math.sin(a) * math.cos(p), math.cos(a) * math.cos(p), math.sin(p)])
    right0 = np.array([math.cos(a), -math.sin(a), 0.0])
    down0 = np.cross(forward, right0)
    right = math.cos(r) * right0 + math.sin(r) * down0
    down = -math.sin(r) * right0 + math.cos(r) * down0
    return np.vstack([right, down, forward])


def angles_from_rotation(R: np.ndarray) -> tuple[float, float, float]:
    """(azimuth_deg in [0, 360), pitch_deg, roll_deg) of a world->camera rotation."""
    R = np.asarray(R, dtype=float)
    forward = R[2]
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, forward[2]))))
    azimuth = math.degrees(math.atan2(forward[0], forward[1])) % 360.0
    a = math.radians(azimuth)
    right0 = np.array([math.cos(a), -math.sin(a), 0.0])
    down0 = np.cross(forward, right0)
    roll = math.degrees(math.atan2(float(R[0] @ down0), float(R[0] @ right0)))
    return azimuth, pitch, roll


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle (deg) of the relative rotation between two rotation matrices."""
    M = np.asarray(Ra) @ np.asarray(Rb).T
    c = (np.trace(M) - 1.0) / 2.0
    s = 0.5 * math.sqrt(
        (M[2, 1] - M[1, 2]) ** 2 + (M[0, 2] - M[2, 0]) ** 2 + (M[1, 0] - M[0, 1]) ** 2
    )
    return math.degrees(math.atan2(s, c))  # stable for small and large angles


@dataclass
class Camera:
    """A calibrated, posed camera.

    width, height: image size (px). K: (3, 3) intrinsics. dist: (5,) OpenCV k1 k2 p1 p2 k3.
    R: (3, 3) world->camera rotation. C: (3,) centre in the project CRS (m).
    """

    width: int
    height: int
    K: np.ndarray
    R: np.ndarray
    C: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.C = np.asarray(self.C, dtype=np.float64).reshape(3)
        d = np.zeros(5)
        given = np.asarray(self.dist, dtype=np.float64).ravel()
        d[: min(5, given.size)] = given[:5]
        self.dist = d
        self.width = int(self.width)
        self.height = int(self.height)

    # ---- construction -------------------------------------------------------------
    @classmethod
    def from_pose(
        cls,
        width: int,
        height: int,
        position,
        azimuth_deg: float,
        pitch_deg: float,
        roll_deg: float = 0.0,
        focal_px: float | None = None,
        *,
        focal_length_mm: float | None = None,
        pixel_size_um: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
        dist=None,
    ) -> Camera:
        """Camera from position (E, N, H), angles (deg) and a focal length.

        Give ``focal_px`` or both ``focal_length_mm`` and ``pixel_size_um``. The principal
        point defaults to the image centre ((W-1)/2, (H-1)/2).
        """
        if focal_px is None:
            if focal_length_mm is None or pixel_size_um is None:
                raise InputError("expected focal_px, or focal_length_mm and pixel_size_um")
            focal_px = focal_length_mm * 1000.0 / pixel_size_um
        cx = (width - 1) / 2.0 if cx is None else cx
        cy = (height - 1) / 2.0 if cy is None else cy
        K = np.array([[focal_px, 0, cx], [0, focal_px, cy], [0, 0, 1.0]])
        return cls(
            width,
            height,
            K,
            rotation_from_angles(azimuth_deg, pitch_deg, roll_deg),
            np.asarray(position, dtype=float),
            np.zeros(5) if dist is None else dist,
        )

    # ---- derived quantities -------------------------------------------------------
    @property
    def focal_px(self) -> float:
        """Mean focal length (px)."""
        return float((self.K[0, 0] + self.K[1, 1]) / 2.0)

    @property
    def angles(self) -> tuple[float, float, float]:
        """(azimuth_deg, pitch_deg, roll_deg)."""
        return angles_from_rotation(self.R)

    @property
    def rvec_tvec(self) -> tuple[np.ndarray, np.ndarray]:
        """OpenCV (rvec (3,), tvec (3,)) with ``tvec = -R @ C`` (world origin, not local)."""
        rvec, _ = cv2.Rodrigues(self.R)
        return rvec.ravel(), -self.R @ self.C

    def copy(self) -> Camera:
        return Camera(
            self.width, self.height, self.K.copy(), self.R.copy(), self.C.copy(), self.dist.copy()
        )

    # ---- projection ---------------------------------------------------------------
    def to_camera(self, xyz: np.ndarray) -> np.ndarray:
        """World points (N, 3) in the project CRS -> camera-frame points (N, 3) (m)."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        return (xyz - self.C) @ self.R.T

    def distort_normalized(self, xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Apply OpenCV distortion to normalised coordinates (arrays of equal shape)."""
        k1, k2, p1, p2, k3 = self.dist
        if not np.any(self.dist):
            return xn, yn
        r2 = xn * xn + yn * yn
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2**3
        xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
        yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
        return xd, yd

    def fold_radius(self) -> float:
        """Undistorted normalised radius beyond which the radial distortion polynomial stops
        increasing (strong barrel distortion: k1, k2 < 0); beyond it the model folds points
        from outside the field of view back into the image. inf when it increases up to
        r = 10 (45 deg off-axis is r = 1)."""
        k1, k2, _, _, k3 = self.dist
        if not (k1 or k2 or k3):
            return math.inf
        r = np.linspace(1e-3, 10.0, 20000)
        r2 = r * r
        slope = 1 + 3 * k1 * r2 + 5 * k2 * r2 * r2 + 7 * k3 * r2**3  # d(r_distorted) / dr
        bad = np.flatnonzero(slope <= 0)
        return float(r[bad[0]]) if len(bad) else math.inf

    def project(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> (pixels (N, 2) float64, depth (N,) m along the optical axis).

        Points behind the camera get NaN pixels (depth <= 0 is returned as is), and so do
        points beyond :meth:`fold_radius` (not imaged by this lens model).
        """
        pc = self.to_camera(xyz)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = np.where(z > 0, pc[:, 0] / z, np.nan)
            yn = np.where(z > 0, pc[:, 1] / z, np.nan)
        fold = self.fold_radius()
        if math.isfinite(fold):
            with np.errstate(invalid="ignore"):
                beyond = xn * xn + yn * yn > fold * fold
            xn = np.where(beyond, np.nan, xn)
            yn = np.where(beyond, np.nan, yn)
        xd, yd = self.distort_normalized(xn, yn)
        K = self.K
        u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
        v = K[1, 1] * yd + K[1, 2]
        return np.column_stack([u, v]), z

    def distorted_normalized(self, px: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) -> distorted normalised image coordinates (N, 2) (K^-1 only)."""
        px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        K = self.K
        yd = (px[:, 1] - K[1, 2]) / K[1, 1]
        xd = (px[:, 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
        return np.column_stack([xd, yd])

    def undistort_normalized(self, px: np.ndarray, iterations: int = 12) -> np.ndarray:
        """Pixels (N, 2) -> undistorted normalised image coordinates (N, 2).

        Newton iterations on the distortion model (Jacobian by central differences), which
        converge to ~1e-12 in a few steps wherever the lens model is invertible.
        """
        xd, yd = self.distorted_normalized(px).T
        if not np.any(self.dist):
            return np.column_stack([xd, yd])
        xn, yn = xd.copy(), yd.copy()
        h = 1e-6
        for _ in range(iterations):
            xe, ye = self.distort_normalized(xn, yn)
            rx, ry = xe - xd, ye - yd
            if np.nanmax(np.abs(rx) + np.abs(ry)) < 1e-13:
                break
            x1, y1 = self.distort_normalized(xn + h, yn)
            x2, y2 = self.distort_normalized(xn - h, yn)
            x3, y3 = self.distort_normalized(xn, yn + h)
            x4, y4 = self.distort_normalized(xn, yn - h)
            a, c = (x1 - x2) / (2 * h), (y1 - y2) / (2 * h)  # d(xe, ye)/dxn
            b, d = (x3 - x4) / (2 * h), (y3 - y4) / (2 * h)  # d(xe, ye)/dyn
            det = a * d - b * c
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            xn = xn - (d * rx - b * ry) / det
            yn = yn - (-c * rx + a * ry) / det
        return np.column_stack([xn, yn])

    def rays(self, px: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) -> unit ray directions (N, 3) in the world frame (from C)."""
        n = self.undistort_normalized(px)
        d_cam = np.column_stack([n, np.ones(len(n))])
        d = d_cam @ self.R  # R.T @ d_cam for each row
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def in_image(self, px: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) bool: pixel inside the image (with a margin, px)."""
        px = np.asarray(px).reshape(-1, 2)
        return (
            (px[:, 0] >= -0.5 + margin)
            & (px[:, 0] <= self.width - 0.5 - margin)
            & (px[:, 1] >= -0.5 + margin)
            & (px[:, 1] <= self.height - 0.5 - margin)
        )

    # ---- serialisation --------------------------------------------------------------
    def to_dict(self) -> dict:
        az, pitch, roll = self.angles
        return {
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "dist_names": list(DIST_NAMES),
            "R": self.R.tolist(),
            "C": self.C.tolist(),
            "focal_px": self.focal_px,
            "azimuth_deg": az,
            "pitch_deg": pitch,
            "roll_deg": roll,
        }

    @classmethod
    def from_dict(cls, d: dict, *, source: str = "camera") -> Camera:
        try:
            return cls(d["width"], d["height"], d["K"], d["R"], d["C"], d.get("dist", np.zeros(5)))
        except KeyError as exc:
            raise InputError(
                f"missing key {exc.args[0]!r} in camera description", path=source
            ) from None

    def save_json(self, path, **extra) -> None:
        """Write camera.json atomically; ``extra`` keys (rmse_px, n_inliers, ...) are added."""

        d = self.to_dict()
        d.update(extra)
        atomic_write_text(Path(path), json.dumps(d, indent=2, default=json_default))

    @classmethod
    def load_json(cls, path) -> Camera:
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"cannot read camera JSON ({exc})", path=path) from None
        return cls.from_dict(d, source=str(path))
