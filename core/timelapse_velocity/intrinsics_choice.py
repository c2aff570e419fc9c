"""Which intrinsics the correspondences determine: the camera model chosen by its held-out
error.

The paper's rule fits the principal point and the radial distortion only when the matches
cover the image (:func:`.camera_fit.coverage_ok`). When they do not (snow, sky, moving
ground and the image border leave a few bands of matches), holding those parameters is not
always the safer choice: a webcam's principal point may be 20 px off-centre and its k1 give
5 px at the border, and a camera that must absorb them in its rotation and centre fits its
matches well yet misses the ground between them by pixels. :func:`choose_intrinsics` fits
each candidate model (:data:`INTRINSICS_MODELS`) to the same correspondences and keeps the
one with the lowest spatially cross-validated error (:func:`.camera_fit.heldout_errors`):
a parameter the matches do not determine makes the held-out error worse, not better, so it
is not chosen.

Pixels: (x, y) of the image. World points: project CRS, m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .camera import Camera
from .camera_fit import (
    beats_simpler,
    distortion_plausible,
    heldout_errors,
    refine_camera,
    reprojection_errors,
)

#: candidate models, simplest first: (distortion mode, principal point free)
INTRINSICS_MODELS = (("none", False), ("none", True), ("k1k2", False), ("k1k2", True))
#: the choice is made on at most this many correspondences (a seeded subsample)
MAX_CHOICE_PAIRS = 3000


def model_name(dist_mode: str, fit_pp: bool) -> str:
    """ "none", "pp", "k1k2" or "k1k2+pp": the free intrinsics besides the focal length."""
    parts = ([] if dist_mode == "none" else [dist_mode]) + (["pp"] if fit_pp else [])
    return "+".join(parts) or "none"


@dataclass
class IntrinsicsChoice:
    """camera: the chosen model refitted to every pair. inliers: (N,) bool within the
    threshold. rmse_px: inlier RMS error. dist_mode: "none" | "k1k2". fit_pp: principal
    point free. scores: {model name: held-out median + 95th percentile (px), inf when the
    model was not admissible}."""

    camera: Camera
    inliers: np.ndarray
    rmse_px: float
    dist_mode: str
    fit_pp: bool
    scores: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return model_name(self.dist_mode, self.fit_pp)


@dataclass(frozen=True)
class ChoiceSettings:
    """How :func:`choose_intrinsics` fits each model. prior_pp: (2,) px, the principal point
    of a model that holds it. ransac_px: inlier threshold. priors: the Gaussian priors of
    :func:`.camera_fit.refine_camera` or None. max_pp_shift_px: a model whose principal point
    moves farther from ``prior_pp`` is not admissible. dist_modes: the distortion modes to
    try; allow_pp: may the principal point be free."""

    prior_pp: tuple[float, float]
    ransac_px: float = 2.0
    fit_focal: bool = True
    priors: tuple | None = None
    f_scale: float = 0.5
    max_pp_shift_px: float = math.inf
    dist_modes: tuple[str, ...] = ("none", "k1k2")
    allow_pp: bool = True
    seed: int = 0


def _fit_model(cam: Camera, px, xyz, inliers, dist_mode: str, fit_pp: bool, s: ChoiceSettings):
    """The model refitted from ``cam`` (3 rounds of refinement and inlier re-selection)."""
    start = cam.copy()
    if dist_mode == "none":
        start.dist[:] = 0.0
    else:
        start.dist[2:] = 0.0
    if not fit_pp:
        start.K[0, 2], start.K[1, 2] = s.prior_pp
    origin = start.C.copy()
    X_ = xyz - origin
    inl = np.asarray(inliers, bool)
    for _ in range(3):
        if inl.sum() < 12:
            return None, inl
        start = refine_camera(
            start, px, X_, origin, inl, s.fit_focal, fit_pp, dist_mode, s.f_scale, priors=s.priors
        )
        inl = reprojection_errors(start, px, xyz)[1] < s.ransac_px
    return start, inl


def _admissible(cam: Camera | None, inl, dist_mode: str, s: ChoiceSettings) -> bool:
    if cam is None or inl.sum() < 12:
        return False
    if dist_mode != "none" and not distortion_plausible(cam):
        return False
    return bool(np.max(np.abs(cam.K[:2, 2] - np.asarray(s.prior_pp))) <= s.max_pp_shift_px)


def _score(cam: Camera, px, xyz, inl, dist_mode: str, fit_pp: bool, s: ChoiceSettings) -> float:
    """Held-out median over every pair + 95th percentile over the inliers (px)."""
    held = heldout_errors(
        cam,
        px,
        xyz,
        fit_mask=inl,
        fit_focal=s.fit_focal,
        fit_pp=fit_pp,
        dist_mode=dist_mode,
        priors=s.priors,
        f_scale=s.f_scale,
    )
    h_all, h_in = held[np.isfinite(held)], held[inl & np.isfinite(held)]
    if not len(h_all) or not len(h_in):
        return math.inf
    return float(np.median(h_all) + np.percentile(h_in, 95))


def choose_intrinsics(cam: Camera, px, xyz, inliers, settings: ChoiceSettings) -> IntrinsicsChoice:
    """The model of :data:`INTRINSICS_MODELS` (within ``settings``) that the correspondences
    ``px`` (N, 2) <-> ``xyz`` (N, 3, world) determine best, refitted from ``cam`` (the
    resection's camera) with ``inliers`` (N,) bool as the start. Models are scored by their
    held-out error on a seeded subsample of at most :data:`MAX_CHOICE_PAIRS` pairs, simplest
    first; a richer model is chosen only when it scores lower than the current choice by
    more than :data:`.camera_fit.MODEL_MARGIN`. Models whose distortion is implausible or
    whose principal point moves more than ``max_pp_shift_px`` are not admissible. When
    none is admissible, the simplest model is returned (as fitted)."""
    s = settings
    px = np.asarray(px, float).reshape(-1, 2)
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    inliers = np.asarray(inliers, bool)
    sub = np.arange(len(px))
    if len(px) > MAX_CHOICE_PAIRS:
        rng = np.random.default_rng(s.seed)
        sub = np.sort(rng.choice(len(px), MAX_CHOICE_PAIRS, replace=False))
    models = [
        (dm, pp) for dm, pp in INTRINSICS_MODELS if dm in s.dist_modes and (s.allow_pp or not pp)
    ]
    scores: dict[str, float] = {}
    chosen: tuple[str, bool] | None = None
    chosen_score = math.inf
    for dm, pp in models:
        fitted, inl = _fit_model(cam, px[sub], xyz[sub], inliers[sub], dm, pp, s)
        score = math.inf
        if _admissible(fitted, inl, dm, s):
            score = _score(fitted, px[sub], xyz[sub], inl, dm, pp, s)
        scores[model_name(dm, pp)] = score
        if chosen is None or beats_simpler(score, chosen_score):
            chosen, chosen_score = (dm, pp), score
    if chosen is None:
        raise ValueError(f"no candidate model for distortion modes {s.dist_modes}")
    dm, pp = chosen
    fitted, inl = _fit_model(cam, px, xyz, inliers, dm, pp, s)
    if fitted is None:  # too few inliers on every pair: keep the start camera
        fitted, inl = cam.copy(), inliers
    err = reprojection_errors(fitted, px, xyz)[1]
    rmse = float(np.sqrt(np.mean(err[inl] ** 2))) if inl.any() else math.inf
    return IntrinsicsChoice(fitted, inl, rmse, dm, pp, scores)
