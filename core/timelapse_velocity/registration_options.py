"""Tuning options of :func:`registration.register_camera`: one frozen dataclass, with the
default, choices and limits of each option declared once (:func:`schema.setting`).

``register_camera(image, cloud, approx, RegistrationOptions(matcher="sift"), mask=...)``;
a project's ``[registration]`` section builds one with ``project.registration.options(...)``.
Pixels (px) are image pixels of the reference frame.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

from .errors import InputError
from .schema import declared, problems, setting

#: distortion modes of the resection (:func:`resection.resect`)
DISTORTION_MODES = ("none", "auto", "k1k2", "full")
#: ``[camera] distortion`` of project.toml -> the resection's distortion mode
CAMERA_DISTORTION = {"none": "none", "auto": "auto", "k1k2p1p2k3": "full"}


@dataclass(frozen=True)
class RegistrationOptions:
    """How :func:`registration.register_camera` registers (see its docstring for the loop)."""

    matcher: str = setting("lightglue", choices=declared("matching", "METHODS"))
    """Feature matcher of the real image vs the rendering."""
    iterations: int = setting(3, min=1)
    """Normal number of render-match-resect loops."""
    max_assign_px: float = setting(2.5, gt=0)
    """A keypoint takes the 3D point of the nearest valid rendered pixel within this (px)."""
    distortion: str = setting("auto", choices=DISTORTION_MODES)
    """"none", "auto" (k1, k2 when the inliers cover the image), "k1k2" or "full"."""
    min_inliers: int = setting(30, min=6)
    """Fewer inliers is a failure."""
    ransac_px: float = setting(2.0, gt=0)
    """Final inlier threshold (px)."""
    fallback_matcher: str = setting("auto", choices=declared("matching", "FALLBACK_CHOICES"))
    """Matcher added in an iteration whose matches leave fewer than ``min_inliers`` usable
    pairs: "auto" (SIFT for the learned matchers, LightGlue for SIFT where it loads), a
    matcher, or "none" (:func:`matching.fallback_for`)."""
    max_keypoints: int = setting(4096, min=1)
    """Keypoints per image of the feature matchers."""
    max_focal_change: float = setting(0.3, min=0)
    """A larger relative change of the focal length is a failure."""
    max_centre_move_m: float = setting(200.0, min=0)
    """A camera centre moved farther (m) is a failure."""
    max_rmse_px: float = setting(10.0, gt=0)
    """A larger inlier RMSE (px) is a failure."""
    max_principal_point_shift_rel: float = setting(0.05, min=0)
    """A principal point moved by more than this share of the image size: a warning."""
    fit_focal: bool = True
    """Passed to ``resect``."""
    fit_principal_point: bool = True
    """Passed to ``resect``."""
    choose_intrinsics: bool = True
    """With ``distortion="auto"``: when the inliers do not cover the image, the principal
    point and k1, k2 are still fitted if that lowers the held-out error
    (:func:`intrinsics_choice.choose_intrinsics`); False: held, as the paper does."""
    render_options: Mapping | None = None
    """Changes to the default ``render.RenderOptions`` by name (e.g. ``{"fill": False}``)."""
    seed: int = 0
    """Seeds OpenCV's RNG and the DLT RANSAC: reproducible results."""
    dense_step_px: int = setting(8, min=0)
    """Grid step (px) of the dense NCC matches of the fine iterations (0: none)."""
    dense_min_ncc: float = setting(0.6, min=-1, max=1)
    """Dense matches need an NCC peak at least this."""
    near_ground_scale: int = setting(2, min=0)
    """Near-ground matches (:mod:`near_ground`) on the images reduced this many times, in
    the fine iterations of a registration whose inliers leave much of the visible ground
    nearer than themselves (0: none)."""
    converge_median_px: float = setting(0.1, gt=0)
    """Converged when the image of the visible cloud changed by less (median, px) ..."""
    converge_p95_px: float = setting(0.3, gt=0)
    """... and by less than this (95th percentile, px)."""
    max_extra_iterations: int = setting(5, min=0)
    """Iterations allowed beyond ``iterations`` until converged."""
    max_heldout_px: float = setting(1.0, gt=0)
    """A camera whose held-out reprojection error (median, px) is larger is refused."""
    warn_heldout_median_px: float = setting(0.5, gt=0)
    """A kept camera whose held-out median (px) is larger gets a warning."""
    warn_heldout_p95_px: float = setting(3.0, gt=0)
    """A kept camera whose held-out 95th percentile (px) is larger gets a warning."""

    def __post_init__(self):
        for name, msg in problems(self):
            raise InputError(f"registration option {name}: {msg}", key=f"registration.{name}")

    def replace(self, **changes) -> RegistrationOptions:
        """A copy with some options changed (checked like the constructor's)."""
        return dataclasses.replace(self, **changes)
