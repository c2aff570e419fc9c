"""Image-to-geometry registration: resection from 2D-3D points and the render-match-resect loop.

:func:`resect` fits a pinhole camera (pose, focal length, principal point, optional OpenCV
distortion) to pixel <-> world correspondences: RANSAC (OpenCV PnP from an approximate
camera and/or P4Pf LO-RANSAC, :mod:`.resection_ransac`) followed by robust
Levenberg-Marquardt (``scipy`` ``least_squares``, soft-L1 loss) with re-selection of
inliers. World points are shifted to a local origin (the approximate camera centre, else
their median) before any float work.

:func:`register_camera` follows Hendrickx et al.: render the coloured point cloud from the
current camera, match the real image against the rendering, reject outliers with a
fundamental-matrix RANSAC between the two images, give each synthetic keypoint the 3D point
of the nearest valid rendered pixel (within ``max_assign_px``), resect, and iterate from the
new pose. It raises :class:`RegistrationError` (after writing a diagnostic figure) rather
than return a doubtful camera.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

import cv2
import numpy as np

from .camera import Camera, rotation_angle_deg
from .camera_fit import (
    count_inliers,
    coverage_ok,
    distortion_plausible,
    heldout_errors,
    parameter_sigmas,
    refine_camera,
    reprojection_errors,
)
from .errors import InputError, RegistrationError
from .intrinsics_choice import ChoiceSettings, choose_intrinsics, model_name
from .io_utils import atomic_path
from .matching import (
    METHODS,
    DenseMatchOptions,
    Matches,
    dense_matches_ncc,
    extract_features,
    fallback_for,
    guided_matches_ncc,
    match_images,
)
from .registration_options import DISTORTION_MODES, RegistrationOptions
from .render import render
from .resection_ransac import RansacOptions, ransac_camera

log = logging.getLogger(__name__)

LOW_INLIER_SHARE = 0.3  # resect warns when fewer of the valid pairs are inliers
MAX_ABS_PX, MAX_ABS_WORLD_M = 1e7, 1e9  # larger |coordinates| are not valid pairs


@dataclass
class ResectionResult:
    """camera: fitted Camera. inliers: (N,) bool. rmse_px: inlier RMS reprojection error (px).
    residuals_px: (N, 2) reprojection residuals of all points (projected - observed).
    distortion_fitted: whether distortion coefficients were estimated."""

    camera: Camera
    inliers: np.ndarray
    rmse_px: float
    residuals_px: np.ndarray
    distortion_fitted: bool = False

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))


@dataclass
class RegistrationResult:
    """Outcome of :func:`register_camera`.

    camera: registered Camera (of the kept iteration, ``best_iteration``). rmse_px /
    n_inliers / n_matches: of that iteration. iterations: one dict per iteration (k, matches,
    feature_matches, dense_matches, fallback_matches, geometric_inliers, assigned, inliers,
    rmse_px, heldout_median_px, heldout_p95_px, image_change_median_px, image_change_p95_px,
    coverage, sigmas, centre_change_m, rotation_change_deg, focal_change_rel, shift_px,
    converged, seconds). rendering: the rendering from the kept camera (reuse it for
    back-projection). converged: the last iteration met the convergence test (see
    :func:`register_camera`). heldout_px: {median, p95} spatially cross-validated
    reprojection error (px). coverage: share of 8x6 image cells with >= 3 inliers. sigmas:
    {rotation_deg, centre_m, focal_px, principal_point_px} (:func:`parameter_sigmas`).
    warnings: sentences for the run summary and the report. match_depth: the matches' ranges
    against the visible ground's (:func:`match_depth`).
    """

    camera: Camera
    rmse_px: float
    n_inliers: int
    n_matches: int
    iterations: list = field(default_factory=list)
    distortion_fitted: bool = False
    rendering: object = None
    converged: bool = False
    heldout_px: dict = field(default_factory=dict)
    coverage: float = 0.0
    sigmas: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    best_iteration: int = 0
    match_depth: dict = field(default_factory=dict)

    def quality(self) -> dict:
        """The camera-quality keys of camera.json: heldout_px {median, p95}, coverage,
        sigmas {rotation_deg, centre_m, focal_px, principal_point_px}, iterations (history),
        best_iteration, converged, warnings, match_depth (:func:`match_depth`)."""
        return _finite_or_none(
            {
                "heldout_px": dict(self.heldout_px),
                "coverage": float(self.coverage),
                "sigmas": dict(self.sigmas),
                "iterations": list(self.iterations),
                "best_iteration": int(self.best_iteration),
                "converged": bool(self.converged),
                "warnings": list(self.warnings),
                "match_depth": dict(self.match_depth),
            }
        )


def _finite_or_none(v):
    """JSON-safe copy: non-finite floats (inf sigmas, no image change yet) -> None."""
    if isinstance(v, dict):
        return {k: _finite_or_none(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite_or_none(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


# ==== resection ==============================================================================
def resect(
    px,
    xyz,
    approx: Camera | None = None,
    *,
    width: int | None = None,
    height: int | None = None,
    ransac_px: float = 2.0,
    fit_focal: bool = True,
    fit_principal_point: bool = True,
    distortion: str = "none",
    min_inliers: int = 6,
    prior: Camera | None | str = "approx",
    focal_sigma_rel: float = 0.1,
    principal_point_sigma_rel: float = 0.05,
    seed: int = 0,
    ransac: RansacOptions | None = None,
) -> ResectionResult:
    """Robust camera resection from pixel <-> world correspondences.

    px: (N, 2) float pixels. xyz: (N, 3) float world points (project CRS, m).
    approx: approximate Camera (gives K for the PnP start, the focal / principal point kept
    when not fitted, and the local origin; it bounds the focal search of the RANSAC) or
    None (N >= 6). Initial cameras: OpenCV PnP RANSAC from ``approx``, ``approx`` itself,
    and, without ``approx`` or when those keep < 50 % of the pairs, the P4Pf LO-RANSAC of
    :func:`timelapse_velocity.resection_ransac.ransac_camera` (principal point at the image
    centre or ``approx``'s; handles >= 80 % outliers; the same result for any ``seed``;
    ``ransac``: its options, default :class:`RansacOptions`).
    width, height: image size (px); default from ``approx``.
    ransac_px: inlier threshold (px). distortion: "none" | "auto" (k1, k2 when inliers cover
    >= 70 % of a 4x4 grid with >= 5 each) | "k1k2" | "full" (k1 k2 p1 p2 k3).
    prior: camera whose focal length and principal point act as weak Gaussian priors
    (sigma ``focal_sigma_rel`` * f and ``principal_point_sigma_rel`` * max(W, H)); they only
    matter where the points leave the intrinsics undetermined (e.g. a narrow band of far
    points: principal point vs rotation, focal length vs distance). "approx" (default):
    ``approx``; None: no priors.
    Pairs with NaN / inf or absurd coordinates (|px| >= 1e7, |xyz| >= 1e9) are not used.
    Logs a warning when fewer than 30 % of the valid pairs are inliers.
    Raises InputError for malformed input, RegistrationError when fewer than
    ``min_inliers`` inliers remain.
    """
    try:
        px = np.asarray(px, float).reshape(-1, 2)
        xyz = np.asarray(xyz, float).reshape(-1, 3)
    except (TypeError, ValueError) as exc:
        raise InputError(
            f"resect: expected pixels (N, 2) and world points (N, 3) as numbers: {exc}"
        ) from None
    if len(px) != len(xyz):
        raise InputError(f"expected as many pixels as world points, got {len(px)} and {len(xyz)}")
    if distortion not in DISTORTION_MODES:
        raise InputError(
            f"expected distortion in {DISTORTION_MODES}, got {distortion!r}",
            key="registration.distortion",
        )
    with np.errstate(invalid="ignore"):  # NaN, inf and absurd magnitudes: not valid pairs
        ok = np.all(np.abs(px) < MAX_ABS_PX, axis=1) & np.all(np.abs(xyz) < MAX_ABS_WORLD_M, axis=1)
    if approx is not None:
        width = approx.width if width is None else width
        height = approx.height if height is None else height
    if width is None or height is None:
        raise InputError("resect: give width and height (or an approximate camera)")
    if not (int(width) > 0 and int(height) > 0):
        raise InputError(f"resect: expected a positive image size, got {width}x{height} px")
    if approx is None and not (fit_focal and fit_principal_point):
        raise InputError(
            "resect: fit_focal=False / fit_principal_point=False need an "
            "approximate camera that holds the fixed values"
        )
    n_ok = int(ok.sum())
    n_need = max(6 if approx is None else 4, min_inliers)
    if n_ok < n_need:
        raise RegistrationError(
            f"resection needs at least {n_need} valid 2D-3D correspondences, got {n_ok}"
        )
    n_distinct = len(np.unique(xyz[ok], axis=0))
    if n_distinct < n_need:
        raise RegistrationError(
            f"resection needs at least {n_need} distinct world points, "
            f"got {n_distinct} among {n_ok} correspondences"
        )
    spread = np.linalg.svd(xyz[ok] - xyz[ok].mean(axis=0), compute_uv=False)
    if spread[1] <= 1e-6 * spread[0]:
        raise RegistrationError(
            f"resection: the {n_ok} world points lie on one line; a "
            "camera needs points spread over an area"
        )
    origin = approx.C.copy() if approx is not None else np.median(xyz[ok], axis=0)
    P_, X_ = px[ok], xyz[ok] - origin
    cv2.setRNGSeed(int(seed))  # solvePnPRansac: reproducible
    start_thr = 4.0 * ransac_px

    candidates: list[Camera] = []
    if approx is not None:
        K0 = approx.K.copy()
        K0[0, 1] = 0.0
        rvec0, _ = cv2.Rodrigues(approx.R)
        tvec0 = -approx.R @ (approx.C - origin)
        try:
            okp, rvec, tvec, _ = cv2.solvePnPRansac(
                X_.astype(np.float64),
                P_.astype(np.float64),
                K0,
                approx.dist,
                rvec0.copy(),
                tvec0.reshape(3, 1).copy(),
                useExtrinsicGuess=True,
                iterationsCount=1000,
                reprojectionError=float(start_thr),
                confidence=0.999,
                flags=cv2.SOLVEPNP_ITERATIVE,
            )
        except cv2.error:
            okp = False
        if okp:
            R = cv2.Rodrigues(rvec)[0]
            candidates.append(
                Camera(width, height, K0, R, -R.T @ tvec.ravel() + origin, approx.dist.copy())
            )
        candidates.append(approx.copy())
    if len(P_) >= 6 and (
        approx is None
        or not candidates
        or count_inliers(candidates[0], P_, X_ + origin, start_thr) < 0.5 * len(P_)
    ):
        # P4Pf LO-RANSAC (principal point: the approximate camera's or the image centre)
        found = ransac_camera(
            P_,
            X_,
            width,
            height,
            2.0 * ransac_px,
            origin=origin,
            approx=approx,
            fit_focal=fit_focal or approx is None,
            seed=seed,
            options=ransac,
        )
        if found is not None:
            cam = found.camera
            cam.dist = approx.dist.copy() if approx is not None else np.zeros(5)
            candidates.append(cam)
    if not candidates:
        raise RegistrationError(
            f"resection found no initial camera from {len(P_)} "
            "correspondences (RANSAC found no camera with >= 6 inliers); "
            "give an approximate camera or check the pairs"
        )

    # robust-fit the candidates, most initial inliers first; stop once one keeps >= 50 %
    candidates.sort(key=lambda c: -count_inliers(c, P_, X_ + origin, start_thr))
    if isinstance(prior, str) and prior != "approx":
        raise InputError(f'prior: expected a Camera, None or "approx", got {prior!r}', key="prior")
    prior_cam: Camera | None = approx if isinstance(prior, str) else prior
    priors = None
    if prior_cam is not None:
        sig_px = max(0.5, ransac_px / 4)
        sig_f = focal_sigma_rel * prior_cam.focal_px
        sig_c = principal_point_sigma_rel * max(width, height)
        priors = (
            np.array([prior_cam.focal_px, prior_cam.K[0, 2], prior_cam.K[1, 2]]),
            np.array([sig_px / sig_f, sig_px / sig_c, sig_px / sig_c]),
        )
    intrinsics = (fit_focal, fit_principal_point, distortion)
    setup = _FitSetup(P_, X_, origin, ransac_px, start_thr, *intrinsics, width, height, priors)
    best: tuple | None = None
    for cam in candidates:
        if best is not None and best[1].sum() >= 0.5 * len(P_):
            break
        fitted = _robust_fit(cam, setup)
        if best is None or (fitted[1].sum(), -fitted[2]) > (best[1].sum(), -best[2]):
            best = fitted
    assert best is not None  # candidates is not empty
    cam, inl_ok, rmse, dist_fitted = best
    inliers = np.zeros(len(px), bool)
    inliers[np.flatnonzero(ok)] = inl_ok
    res_all = np.full((len(px), 2), np.nan)
    res_all[ok] = reprojection_errors(cam, px[ok], xyz[ok])[0]
    if inliers.sum() < min_inliers:
        raise RegistrationError(
            f"resection kept {int(inliers.sum())} inliers of {len(px)} "
            f"correspondences (< {min_inliers}) at {ransac_px} px"
        )
    if inliers.sum() < LOW_INLIER_SHARE * n_ok:
        log.warning(
            "resection: only %d of %d valid 2D-3D pairs (%.0f %%) fit the camera "
            "within %.1f px (< %.0f %%): check the pairs (sky, foreground, moving "
            "ground) or give an approximate camera",
            int(inliers.sum()),
            n_ok,
            100.0 * inliers.sum() / n_ok,
            ransac_px,
            100 * LOW_INLIER_SHARE,
        )
    return ResectionResult(cam, inliers, rmse, res_all, dist_fitted)


@dataclass(frozen=True)
class _FitSetup:
    """What every robust fit of one resection shares: the pairs (``P`` (N, 2) px, ``X``
    (N, 3) m relative to ``origin``), the final and the starting inlier threshold (px), which
    intrinsics may move, the distortion mode, the image size and the intrinsics priors."""

    P: np.ndarray
    X: np.ndarray
    origin: np.ndarray
    ransac_px: float
    start_thr: float
    fit_focal: bool
    fit_pp: bool
    distortion: str
    width: int
    height: int
    priors: tuple | None = None


def _robust_fit(cam, setup: _FitSetup):
    """Alternate LM refinement and inlier selection with a threshold shrinking to
    ``setup.ransac_px`` -> (camera, inliers (N,) bool, rmse px, distortion fitted)."""
    P_, X_, origin = setup.P, setup.X, setup.origin
    ransac_px, start_thr, fit_focal = setup.ransac_px, setup.start_thr, setup.fit_focal
    fit_pp, distortion, priors = setup.fit_pp, setup.distortion, setup.priors
    width, height = setup.width, setup.height

    def refine(cam, inl, fit_pp, dist_mode, f_scale):
        return refine_camera(
            cam, P_, X_, origin, inl, fit_focal, fit_pp, dist_mode, f_scale=f_scale, priors=priors
        )

    X_world = X_ + origin
    _, err = reprojection_errors(cam, P_, X_world)
    thr = start_thr
    inl = err < thr
    dist_mode = "none" if distortion in ("none", "auto") else distortion
    cam = cam.copy()
    incoming_dist = np.asarray(cam.dist, float).copy()
    incoming_pp = cam.K[:2, 2].copy()
    if distortion == "auto" and np.any(cam.dist[:2]):
        dist_mode = "k1k2"  # keep refining the incoming k1, k2 (checked for coverage below)
        cam.dist[2:] = 0.0
    elif distortion in ("none", "auto"):
        cam.dist[:] = 0.0  # "auto" adds k1, k2 below once the inliers cover the image
    dist_fitted = False
    prev = None
    trials = 0
    fit_pp_wanted = fit_pp
    for _ in range(10):
        if inl.sum() < 6:
            break
        # the principal point trades with the rotation unless the points cover the image
        fit_pp = fit_pp_wanted and coverage_ok(P_, inl, width, height)
        cam = refine(cam, inl, fit_pp, dist_mode, max(0.5, thr / 4))
        _, err = reprojection_errors(cam, P_, X_world)
        thr = max(ransac_px, thr / 2)
        inl = err < thr
        if distortion == "auto" and dist_mode == "none" and trials < 4 and inl.sum() >= 12:
            # try k1, k2: keep them when they explain clearly more points (the inlier set of
            # a distortion-free model may still miss the image border) or when they cover it
            # the trial uses every point within 8x the threshold: a distortion-free model
            # rejects the image border, which is where k1, k2 show
            trials += 1
            wide = err < 8.0 * max(thr, ransac_px * 2)
            trial = refine(cam, wide, fit_pp, "k1k2", max(0.5, thr / 2))
            t_inl = reprojection_errors(trial, P_, X_world)[1] < thr
            if distortion_plausible(trial) and (
                t_inl.sum() > 1.05 * inl.sum()
                or (t_inl.sum() >= inl.sum() and coverage_ok(P_, t_inl, width, height))
            ):
                cam, dist_mode, inl = trial, "k1k2", t_inl
                prev = None
                continue
        key = inl.tobytes()
        if thr == ransac_px and key == prev:
            break
        prev = key
    if dist_mode == "k1k2" and distortion == "auto":
        if coverage_ok(P_, inl, width, height):
            dist_fitted = True
        else:  # inliers do not cover the image: distortion (and the principal point,
            # which would absorb it) are not determined by these points -> held at the
            # incoming camera's (fitted by an earlier registration iteration that covered
            # the image; zeroing it there made the loop oscillate), else zero / the prior's
            cam = cam.copy()
            kept = bool(np.any(incoming_dist[:2]))
            cam.dist[:] = 0.0
            if kept:
                cam.dist[:2] = incoming_dist[:2]
                cam.K[0, 2], cam.K[1, 2] = incoming_pp
            elif priors is not None:
                cam.K[0, 2], cam.K[1, 2] = priors[0][1], priors[0][2]
            for _ in range(3):
                cam = refine(cam, inl, False, "none", max(0.5, ransac_px / 4))
                _, err = reprojection_errors(cam, P_, X_world)
                inl = err < ransac_px
    elif distortion in ("k1k2", "full"):
        dist_fitted = True
    if distortion == "auto" and not dist_fitted:
        log.info(
            "distortion not fitted: inliers do not cover >= 70%% of a 4x4 grid "
            "with >= 5 points each (or no gain); kept the start camera's k1, k2 (or zero)"
        )
    _, err = reprojection_errors(cam, P_, X_world)
    rmse = float(np.sqrt(np.mean(err[inl] ** 2))) if inl.any() else math.inf
    return cam, inl, rmse, dist_fitted


# ==== 2D-3D assignment from a rendering =========================================================
def assign_points(rendering, camera: Camera, xy_synth, *, max_assign_px=2.5, max_range_rel=0.1):
    """3D points for synthetic-image keypoints.

    xy_synth: (M, 2) px in the rendering. Each gets the XYZ of the nearest valid rendered
    pixel within ``max_assign_px``; keypoints on depth discontinuities (range in the 5x5
    window spreading by more than ``max_range_rel``) are dropped. Returns (xyz (M, 3) NaN where
    none, offset (M, 2) = xy_synth - projection of that XYZ by ``camera``, px).
    """
    from scipy.ndimage import distance_transform_edt

    valid = np.asarray(rendering.valid, bool)
    H, W = valid.shape
    dist, (iy, ix) = distance_transform_edt(~valid, return_indices=True)
    xy = np.asarray(xy_synth, float).reshape(-1, 2)
    c = np.clip(np.rint(xy[:, 0]).astype(int), 0, W - 1)
    r = np.clip(np.rint(xy[:, 1]).astype(int), 0, H - 1)
    ny, nx = iy[r, c], ix[r, c]
    d = np.hypot(nx - xy[:, 0], ny - xy[:, 1])
    xyz = rendering.xyz[ny, nx].astype(float)
    bad = (d > max_assign_px) | ~valid[ny, nx]
    rng_m = np.asarray(rendering.range_m, float)
    for i in np.flatnonzero(~bad):
        y0, y1 = max(0, ny[i] - 2), min(H, ny[i] + 3)
        x0, x1 = max(0, nx[i] - 2), min(W, nx[i] + 3)
        w = rng_m[y0:y1, x0:x1]
        w = w[np.isfinite(w)]
        if w.size and (w.max() - w.min()) > max_range_rel * rng_m[ny[i], nx[i]]:
            bad[i] = True
    xyz[bad] = np.nan
    proj, _ = camera.project(np.where(bad[:, None], 0.0, xyz))
    offset = xy - proj
    offset[bad] = np.nan
    return xyz, offset


def _geometric_filter(xy0, xy1, thr=2.0):
    """Inlier mask of a geometric check between two images: the larger inlier set of a
    fundamental-matrix RANSAC (``thr`` px; handles parallax from a wrong centre) and a
    homography RANSAC (``4 * thr`` px; the F test degenerates when the two views nearly
    coincide, i.e. near convergence)."""
    n = len(xy0)
    best = np.zeros(n, bool)
    if n < 8:
        return best
    a = np.ascontiguousarray(xy0, dtype=np.float64)
    b = np.ascontiguousarray(xy1, dtype=np.float64)
    masks = {}
    try:
        Hm, m = cv2.findHomography(a, b, cv2.RANSAC, 4.0 * thr, maxIters=5000, confidence=0.999)
        if Hm is not None and m is not None:
            masks["H"] = m.ravel().astype(bool)
    except cv2.error:
        pass
    if n >= 15:
        try:
            F, m = cv2.findFundamentalMat(a, b, cv2.USAC_MAGSAC, thr, 0.999, 5000)
            if F is not None and m is not None and F.shape == (3, 3):
                masks["F"] = m.ravel().astype(bool)
        except cv2.error:
            pass
    if not masks:
        return best
    nh = int(masks["H"].sum()) if "H" in masks else -1
    nf = int(masks["F"].sum()) if "F" in masks else -1
    # F is degenerate (and lets outliers along epipolar lines pass) when a homography
    # explains the matches nearly as well: prefer H then
    return masks["H"] if nh >= 0.8 * nf else masks["F"]


def _shift_px(cam_a: Camera, cam_b: Camera, xyz) -> float:
    """Median pixel displacement of ``xyz`` between two cameras."""
    if len(xyz) == 0:
        return math.inf
    pa, _ = cam_a.project(xyz)
    pb, _ = cam_b.project(xyz)
    return float(np.nanmedian(np.linalg.norm(pa - pb, axis=1)))


# ==== camera quality: image change, held-out error, coverage, parameter sigmas ==================
#: coarse to fine (learned matchers): once the previous iteration changed the image by less
#: than these (median, p95 px), the real keypoints are matched by NCC within this radius (px)
#: around the same position in the rendering instead of by the network
GUIDED_MEDIAN_PX = 1.0
GUIDED_P95_PX = 4.0
GUIDED_RADIUS_PX = 6
#: a fitted principal point farther than this share of the image size from the approximate
#: camera's is held there instead (it trades with the rotation when matches are a narrow band)
PRINCIPAL_POINT_MAX_SHIFT_REL = 0.02
#: coverage grid (columns, rows) and the inliers a cell needs to count as covered
COVERAGE_GRID = (8, 6)
COVERAGE_MIN_PER_CELL = 3
#: a kept camera with less coverage than this gets a warning
COVERAGE_WARN = 0.25
#: an iteration with fewer usable pairs than ``min_inliers`` but at least this many (before
#: any camera was fitted) gives a coarse pose for the next rendering instead of failing
COARSE_MIN_PAIRS = 12
#: visible ground nearer than this share of the matches' 2nd-percentile range is "nearer
#: than the matches"; a kept camera that sees more of it than NEAR_GROUND_WARN_SHARE of the
#: rendered image gets a warning (its error there is extrapolated and grows as 1 / range)
NEAR_GROUND_FACTOR = 0.5
NEAR_GROUND_WARN_SHARE = 0.1


def _cloud_sample(rendering, n: int = 5000, seed: int = 0) -> np.ndarray:
    """(<= n, 3) world XYZ of a random subsample of the rendered (visible) pixels."""
    valid = np.asarray(rendering.valid, bool)
    xyz = np.asarray(rendering.xyz)[valid].astype(float)
    xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
    if len(xyz) > n:
        xyz = xyz[np.random.default_rng(seed).choice(len(xyz), n, replace=False)]
    return xyz


def match_depth(cam: Camera, x_in, visible_xyz) -> dict:
    """How the matches' ranges compare with the visible ground's. x_in: (N, 3) world points
    of the inliers; visible_xyz: (M, 3) a sample of the rendered (visible) cloud. Returns
    {match_range_m: [p2, p50, p98] of the inliers' ranges from ``cam``, nearest_ground_m:
    the visible ground's 2nd-percentile range, nearer_ground_share: share of the visible
    sample nearer than ``NEAR_GROUND_FACTOR`` x the matches' p2 range}. A centre error moves
    ground at range d by ~ f * error / d px: ground much nearer than every match is where the
    camera is extrapolated in depth (a foreground the point cloud is too sparse to texture)."""
    x_in = np.asarray(x_in, float).reshape(-1, 3)
    vis = np.asarray(visible_xyz, float).reshape(-1, 3)
    if not len(x_in) or not len(vis):
        return {"match_range_m": None, "nearest_ground_m": None, "nearer_ground_share": 0.0}
    mr = np.percentile(np.linalg.norm(x_in - cam.C, axis=1), [2, 50, 98])
    vr = np.linalg.norm(vis - cam.C, axis=1)
    return {
        "match_range_m": [float(v) for v in mr],
        "nearest_ground_m": float(np.percentile(vr, 2)),
        "nearer_ground_share": float(np.mean(vr < near_ground_range_m(cam, x_in))),
    }


def _coarse_pose(cam: Camera, px, xyz, o: RegistrationOptions) -> ResectionResult | None:
    """A pose (and focal length, under its prior) from fewer pairs than ``min_inliers``:
    >= ``COARSE_MIN_PAIRS`` usable pairs, principal point and distortion held, threshold
    2x ``ransac_px``; None when that fails or keeps fewer than ``COARSE_MIN_PAIRS``
    inliers."""
    if len(px) < COARSE_MIN_PAIRS:
        return None
    try:
        return resect(
            px,
            xyz,
            cam,
            ransac_px=2.0 * o.ransac_px,
            fit_focal=o.fit_focal,
            fit_principal_point=False,
            distortion="none",
            min_inliers=COARSE_MIN_PAIRS,
            seed=o.seed,
        )
    except RegistrationError:
        return None


def near_ground_range_m(cam: Camera, x_in) -> float:
    """Range (m) below which visible ground is "nearer than the matches":
    ``NEAR_GROUND_FACTOR`` x the 2nd-percentile range of the inliers ``x_in`` (N, 3) from
    ``cam``; 0 without inliers."""
    x_in = np.asarray(x_in, float).reshape(-1, 3)
    if not len(x_in):
        return 0.0
    return float(NEAR_GROUND_FACTOR * np.percentile(np.linalg.norm(x_in - cam.C, axis=1), 2))


def _matched_depth_sample(visible_xyz, cam: Camera, x_in) -> np.ndarray:
    """The points of ``visible_xyz`` (M, 3) not nearer than :func:`near_ground_range_m`."""
    if not len(visible_xyz):
        return visible_xyz
    near = near_ground_range_m(cam, x_in)
    return visible_xyz[np.linalg.norm(visible_xyz - cam.C, axis=1) >= near]


def image_change_px(cam_a: Camera, cam_b: Camera, xyz) -> tuple[float, float]:
    """(median, 95th percentile) px displacement of world points ``xyz`` (N, 3) between the
    projections by two cameras, over the points in front of both and inside image a."""
    if len(xyz) == 0:
        return math.inf, math.inf
    pa, da = cam_a.project(xyz)
    pb, db = cam_b.project(xyz)
    ok = (da > 0) & (db > 0) & cam_a.in_image(pa)
    if not ok.any():
        return math.inf, math.inf
    d = np.linalg.norm(pa[ok] - pb[ok], axis=1)
    return float(np.median(d)), float(np.percentile(d, 95))


def match_coverage(
    px, width: int, height: int, grid=COVERAGE_GRID, min_per_cell: int = COVERAGE_MIN_PER_CELL
) -> float:
    """Share (0..1) of the cells of a ``grid`` = (columns, rows) partition of the image that
    hold >= ``min_per_cell`` of the pixels ``px`` (N, 2)."""
    px = np.asarray(px, float).reshape(-1, 2)
    gx_n, gy_n = grid
    if not len(px):
        return 0.0
    gx = np.clip((px[:, 0] / width * gx_n).astype(int), 0, gx_n - 1)
    gy = np.clip((px[:, 1] / height * gy_n).astype(int), 0, gy_n - 1)
    counts = np.bincount(gy * gx_n + gx, minlength=gx_n * gy_n)
    return float(np.count_nonzero(counts >= min_per_cell) / (gx_n * gy_n))


def cell_percentile(
    px,
    err,
    width: int,
    height: int,
    q: float = 95.0,
    grid=COVERAGE_GRID,
    min_per_cell: int = COVERAGE_MIN_PER_CELL,
) -> float:
    """``q``-th percentile over the image cells (``grid`` = columns, rows; cells with >=
    ``min_per_cell`` finite errors) of the per-cell median of ``err`` (N,) at ``px`` (N, 2):
    a regional error measure that scattered mismatches (which no camera fits) do not move,
    but a camera that is wrong over part of the image does. inf when no cell qualifies."""
    px = np.asarray(px, float).reshape(-1, 2)
    err = np.asarray(err, float)
    ok = np.isfinite(err)
    gx_n, gy_n = grid
    gx = np.clip((px[ok, 0] / width * gx_n).astype(int), 0, gx_n - 1)
    gy = np.clip((px[ok, 1] / height * gy_n).astype(int), 0, gy_n - 1)
    cell = gy * gx_n + gx
    e = err[ok]
    meds = [
        np.median(e[cell == c])
        for c in np.unique(cell)
        if np.count_nonzero(cell == c) >= min_per_cell
    ]
    return float(np.percentile(meds, q)) if meds else math.inf


def _stats(e) -> tuple[float, float]:
    e = np.asarray(e, float)
    e = e[np.isfinite(e)]
    if not len(e):
        return math.inf, math.inf
    return float(np.median(e)), float(np.percentile(e, 95))


# ==== the registration loop ==================================================================
#: an earlier iteration is kept instead of the last only when its score on the last
#: iteration's matches is lower by more than this share
EARLIER_MARGIN = 0.1


def is_converged(change_px, heldout_px, o: RegistrationOptions, fine: bool) -> bool:
    """Whether an iteration converged: a ``fine`` one (dense matching tried, or none asked
    for) whose image change (median, p95 px of the visible cloud between the cameras) is
    below ``o.converge_median_px`` / ``o.converge_p95_px`` or, if larger, half the
    camera's held-out error (median, p95 px): a change below that is the fit's noise, not
    progress (a few hundred SIFT matches move the image by ~0.1 px per iteration). A camera
    whose held-out error could not be measured (inf: too few pairs per fold) has not
    converged."""
    (ch_med, ch_p95), (h_med, h_p95) = change_px, heldout_px
    if not (fine and math.isfinite(h_med) and math.isfinite(h_p95)):
        return False
    return ch_med < max(o.converge_median_px, 0.5 * h_med) and ch_p95 < max(
        o.converge_p95_px, 0.5 * h_p95
    )


def best_iteration(candidates: list[dict]) -> dict | None:
    """The iteration to keep, judged on one set of matches: the last iteration's inliers
    (``p_in`` (N, 2) px <-> ``x_in`` (N, 3) world; its rendering is the closest to the image,
    so its matches cover the most). The last camera is scored by its held-out errors on them
    (``held``), every earlier camera by its plain reprojection errors (it was not fitted to
    them): median + p95 px. The last camera is kept unless an earlier one scores clearly
    lower (by more than ``EARLIER_MARGIN``), then the lowest of those. Each candidate's
    ``info`` gets ``final_matches_px`` [median, p95]. None when there is no candidate.

    Scores of different iterations on their own matches are not comparable: an early
    iteration matches only where the rendering already agreed, and may be pixels off where
    later iterations found matches."""
    if not candidates:
        return None
    last = candidates[-1]
    p, x = last["p_in"], last["x_in"]
    scores = []
    for c in candidates:
        if c is last:
            e = np.asarray(c["held"], float)
        else:
            uv, depth = c["cam"].project(x)
            e = np.where(depth > 0, np.linalg.norm(uv - p, axis=1), 1e6)  # behind: far off
        med, p95 = _stats(e)
        c["info"]["final_matches_px"] = [med, p95]
        scores.append(med + p95)
    best, best_score = last, (1.0 - EARLIER_MARGIN) * scores[-1]
    for c, score in zip(candidates[:-1], scores[:-1]):
        if score < best_score:
            best, best_score = c, score
    return best


def register_camera(
    image,
    cloud,
    approx: Camera,
    options: RegistrationOptions | None = None,
    *,
    mask=None,
    diag_dir=None,
    exclude_polygons=None,
    progress=None,
) -> RegistrationResult:
    """Register ``image`` to the point cloud, starting from ``approx``.

    options: the tuning (:class:`~.registration_options.RegistrationOptions`, its defaults
    when None); the option names below are its fields.
    image: (H, W, 3) uint8 RGB of the reference frame (H, W = approx.height, approx.width).
    cloud: PointCloud in the project CRS. mask: (H, W) bool, True where the real image may be
    matched (False on the text banner and sky). Each iteration renders the cloud from the
    current camera (:func:`timelapse_velocity.render.render`), matches (``matcher``: "sift" |
    "lightglue" | "xfeat"; the real image's features are computed once) real vs synthetic
    (synthetic mask: valid geometry), filters the matches by a fundamental-matrix RANSAC,
    assigns 3D points and calls :func:`resect` (pose, focal length, principal point,
    distortion per ``distortion``: "auto" | "none" | "k1k2" | "full", see :func:`resect`).

    Coarse to fine: once the previous iteration's inlier RMSE is < 1.5 px (the rendering
    agrees with the image to ~1 px), dense NCC matches on a grid of ``dense_step_px``
    (:func:`timelapse_velocity.matching.dense_matches_ncc`, 17 px patches, +-3 px search,
    peak NCC >= ``dense_min_ncc``) are added: ~5x more and ~2x better localised
    correspondences. ``dense_step_px`` = 0 disables. Learned matchers: once the previous
    iteration changed the image by < ``GUIDED_MEDIAN_PX`` (median) and < ``GUIDED_P95_PX``
    (p95), the real image's keypoints are matched by NCC within ``GUIDED_RADIUS_PX`` of the
    same position in the rendering (:func:`timelapse_velocity.matching.guided_matches_ncc`)
    instead of by the network: the rendering agrees with the image by then, and the network
    (seconds to minutes on a CPU) is not needed to find the matches.

    Convergence: the image-space change of the visible cloud (a subsample of the rendered
    pixels, without ground nearer than ``NEAR_GROUND_FACTOR`` x the inliers' 2nd-percentile
    range, which the matches do not determine) between this iteration's camera and the
    previous one has median <
    ``converge_median_px`` (or half the held-out median, if larger) and 95th percentile <
    ``converge_p95_px`` (or half the held-out p95) (and the iteration was a fine one, with
    dense matching, unless disabled); the loop stops there, before ``iterations`` if it can,
    else up to ``max_extra_iterations`` more. Raw parameter changes are not tested: principal
    point, pitch and centre trade against each other in a narrow view.

    Quality (each iteration): spatially cross-validated (held-out) reprojection error of the
    correspondences (:func:`heldout_errors`; refitted to the inliers of the other folds):
    median over every correspondence that passed the geometric check, inlier or not (a
    camera wrong over much of the image has a large median); 95th percentile over the
    inliers (how well the camera extrapolates to cells it was not fitted to; over all
    correspondences the p95 measures the mismatches, not the camera), match coverage
    (:func:`match_coverage`), parameter
    sigmas (:func:`parameter_sigmas`). The principal point is fitted only when the inliers
    cover the image (:func:`resect`), under a Gaussian prior at the approximate camera's
    (sigma 5 % of the image size; focal length: 10 %); else held there. A fitted principal
    point that moves more than ``PRINCIPAL_POINT_MAX_SHIFT_REL`` (2 %) of the image size is
    held at the approximate camera's and the resection repeated. The iteration with
    the lowest held-out median + 95th percentile is kept.

    Fallback: an iteration whose matches leave fewer than ``min_inliers`` usable pairs (after
    the geometric check, the 3D assignment and the excluded zones) gets the matches of
    ``fallback_matcher`` (:func:`timelapse_velocity.matching.fallback_for`: by default SIFT
    for the learned matchers, LightGlue for SIFT) on the same image pair added, and so does
    every later iteration (``fallback_matches`` in the history).

    An iteration before any camera was fitted that has fewer usable pairs than
    ``min_inliers`` but >= ``COARSE_MIN_PAIRS`` gives a coarse pose (principal point and
    distortion held, :func:`_coarse_pose`) for the next rendering, once; it is marked
    ``coarse`` in the history and never kept.

    Raises RegistrationError (and writes ``registration_failed.png`` into ``diag_dir``) when
    no iteration succeeded (too few matches / inliers), when the kept camera's held-out
    median exceeds ``max_heldout_px``, its focal length changed by more than
    ``max_focal_change`` (relative), its centre moved more than ``max_centre_move_m`` or its
    RMSE exceeds ``max_rmse_px``. Warnings (``RegistrationResult.warnings``) instead for: a
    held-out median above ``warn_heldout_median_px`` or 95th percentile above
    ``warn_heldout_p95_px``, coverage below
    ``COVERAGE_WARN``, no convergence, a principal point moved by more than
    ``max_principal_point_shift_rel`` of the image size.

    ``diag_dir``: diagnostic PNGs (``registration_matches.png``,
    ``registration_residuals.png``).
    exclude_polygons: optional shapely (Multi)Polygon or sequence of them in the project CRS
    (E, N); matches whose 3D point falls inside are not used for the resection. Pass the
    *moving* zones: the point cloud shows moving ground where it was at the survey date, not
    at the reference frame, so those matches are biased by the displacement since then.
    progress: optional callable ``progress(k, n, info)`` after each iteration (k of at most
    n; info: that iteration's history dict).
    """
    o = RegistrationOptions() if options is None else options
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[:2] != (approx.height, approx.width):
        raise InputError(
            f"expected an image of {approx.width}x{approx.height} px (the "
            f"camera size), got shape {image.shape}"
        )

    cv2.setRNGSeed(int(o.seed))
    ropts = dict(o.render_options or {})
    diag = Path(diag_dir) if diag_dir is not None else None
    excluded = _union_polygons(exclude_polygons)
    W, H = approx.width, approx.height
    cam = approx.copy()
    history: list[dict] = []
    candidates: list[dict[str, Any]] = []  # one per iteration that fitted a camera
    n_max = int(o.iterations) + max(0, int(o.max_extra_iterations))
    features0 = None
    fallback: str | None = None  # the fallback matcher, once needed ("": none)
    fallback_features0 = None  # the real image's features for the fallback matcher
    fallback_since = 0  # the first iteration whose matches the fallback matcher completed
    prior_cam = approx
    sig_px = max(0.5, o.ransac_px / 4)
    priors = (
        np.array([approx.focal_px, approx.K[0, 2], approx.K[1, 2]]),
        np.array(
            [
                sig_px / (0.1 * approx.focal_px),
                sig_px / (0.05 * max(W, H)),
                sig_px / (0.05 * max(W, H)),
            ]
        ),
    )
    choice_settings = ChoiceSettings(
        prior_pp=(float(approx.K[0, 2]), float(approx.K[1, 2])),
        ransac_px=o.ransac_px,
        fit_focal=o.fit_focal,
        priors=priors,
        f_scale=sig_px,
        # the held-out score guards against a principal point that runs off with the
        # rotation; a model is only barred beyond the warning limit (5 % by default)
        max_pp_shift_px=o.max_principal_point_shift_rel * max(W, H),
        dist_modes=("none", "k1k2"),
        allow_pp=o.fit_principal_point,
        seed=o.seed,
    )

    def fail(msg, rendering_, matches_=None, inl_=None, hint=None) -> NoReturn:
        hint = hint or (
            "try a better approximate camera (position / azimuth / pitch / focal "
            "length), ground control points, or another matcher (matcher="
            "'lightglue' or 'sift')"
        )
        path = None
        if diag is not None and rendering_ is not None:
            path = diag / "registration_failed.png"
            try:
                _plot_matches(path, image, rendering_.image, matches_, inl_, title=msg)
            except Exception as exc:  # diagnostics must not hide the real error
                log.warning("could not write %s: %s", path, exc)
                path = None
        where = f"; diagnostic image: {path}" if path else ""
        raise RegistrationError(f"registration failed: {msg}; {hint}{where}")

    converged = False
    failure: tuple | None = None
    rendering = None
    for it in range(n_max):
        t0 = time.perf_counter()
        rendering = render(cloud, cam, **ropts)
        valid = np.asarray(rendering.valid, bool)
        if valid.sum() < 100:
            failure = (
                f"iteration {it + 1}: the point cloud is (almost) not visible from the "
                f"camera ({int(valid.sum())} rendered pixels)",
                rendering,
                None,
                None,
            )
            break
        synth_mask = _erode(valid, 2)
        if features0 is None:  # the real image's features: computed once
            features0 = extract_features(image, o.matcher, mask=mask, max_keypoints=o.max_keypoints)
        prev = history[-1] if history else {}
        fine = (
            o.matcher != "sift"
            and prev.get("image_change_median_px", math.inf) < GUIDED_MEDIAN_PX
            and prev.get("image_change_p95_px", math.inf) < GUIDED_P95_PX
        )
        if fine:  # the rendering agrees with the image to a few px: local NCC at the keypoints
            matches = guided_matches_ncc(
                features0, rendering.image, mask1=synth_mask, radius=GUIDED_RADIUS_PX
            )
        else:
            matches = _match_rendering(image, features0, rendering.image, synth_mask, o.matcher, o)
        n_feature = len(matches)
        n_dense = 0
        fine_stage = bool(history) and history[-1].get("rmse_px", math.inf) < 1.5
        if o.dense_step_px and fine_stage:
            dense = DenseMatchOptions(step=int(o.dense_step_px), min_ncc=o.dense_min_ncc)
            dm = dense_matches_ncc(
                image, rendering.image, mask0=mask, mask1=synth_mask, options=dense
            )
            n_dense = len(dm)
            matches = matches.plus(dm)
        pairs = _pairs(matches, rendering, cam, o, excluded)
        n_fallback = 0
        # too few usable pairs from the matcher (e.g. XFeat against a rendering whose light
        # differs from the photo's): the fallback matcher's on the same pair are added, in
        # this iteration and every later one (the matcher failed once here)
        need_fallback = bool(fallback_since) or int(pairs.use.sum()) < o.min_inliers
        if need_fallback and fallback is None:
            fallback = fallback_for(o.matcher, o.fallback_matcher) or ""  # "": none
            if not fallback:
                log.info("registration: no fallback matcher for %s", o.matcher)
        if need_fallback and fallback:
            if fallback_features0 is None:
                fallback_features0 = extract_features(
                    image, fallback, mask=mask, max_keypoints=o.max_keypoints
                )
            extra = _match_rendering(
                image, fallback_features0, rendering.image, synth_mask, fallback, o
            )
            n_fallback = len(extra)
            log.info(
                "registration iteration %d: %d usable pairs from %s%s; %d more matches from "
                "the fallback matcher %s",
                it + 1,
                int(pairs.use.sum()),
                o.matcher,
                f" (< min_inliers={o.min_inliers})" if not fallback_since else "",
                n_fallback,
                fallback,
            )
            fallback_since = fallback_since or it + 1
            matches = matches.plus(extra)
            pairs = _pairs(matches, rendering, cam, o, excluded)
        geo, xyz, use, n_excluded = pairs.geo, pairs.xyz, pairs.use, pairs.n_excluded
        px_real = matches.xy0 - pairs.offset  # where the real image sees the assigned 3D point
        info: dict[str, Any] = {
            "k": it + 1,
            "iteration": it + 1,
            "matches": len(matches),
            "feature_matches": n_feature,
            "guided": bool(fine),
            "dense_matches": n_dense,
            "fallback_matches": n_fallback,
            "geometric_inliers": int(geo.sum()),
            "assigned": int(use.sum()),
            "excluded_zone": n_excluded,
        }
        failed = None  # why this iteration fitted no camera
        res = None
        pp_held = not o.fit_principal_point
        if use.sum() < o.min_inliers:
            failed = (
                f"iteration {it + 1}: {len(matches)} matches, {int(geo.sum())} pass the "
                f"geometric check, {int(use.sum()) + n_excluded} have 3D points"
                + (f", {n_excluded} of them in the moving zones (not used)" if n_excluded else "")
                + f"; {int(use.sum())} usable (< min_inliers={o.min_inliers})"
            )
        else:
            fit = functools.partial(
                resect,
                px_real[use],
                xyz[use],
                ransac_px=o.ransac_px,
                distortion=o.distortion,
                min_inliers=o.min_inliers,
                fit_focal=o.fit_focal,
                prior=prior_cam,
                seed=o.seed,
            )
            try:
                res = fit(cam, fit_principal_point=o.fit_principal_point)
                if not pp_held and np.max(
                    np.abs(res.camera.K[:2, 2] - approx.K[:2, 2])
                ) > PRINCIPAL_POINT_MAX_SHIFT_REL * max(W, H):
                    # the principal point ran off with the rotation (a narrow band of
                    # matches): hold it at the approximate camera's
                    pp_held = True
                    start = cam.copy()
                    start.K[:2, 2] = approx.K[:2, 2]
                    res = fit(start, fit_principal_point=False)
            except RegistrationError as exc:
                failed = f"iteration {it + 1}: {exc}"
        if res is None:
            first = not candidates and not any(h.get("coarse") for h in history)
            coarse = _coarse_pose(cam, px_real[use], xyz[use], o) if first else None
            if coarse is not None:
                # too few pairs for a camera to keep, enough for a closer rendering: the
                # next iteration matches against it (an approximate camera a few degrees
                # off leaves few matches between a photo and a rendering)
                info.update(coarse=True, inliers=coarse.n_inliers, rmse_px=coarse.rmse_px)
                info["seconds"] = time.perf_counter() - t0
                history.append(info)
                log.info(
                    "registration iteration %d: %s; a coarse pose from %d inliers (RMSE "
                    "%.2f px) for the next rendering",
                    it + 1,
                    failed,
                    coarse.n_inliers,
                    coarse.rmse_px,
                )
                if progress is not None:
                    progress(it + 1, n_max, info)
                cam = coarse.camera
                continue
            history.append(info)
            log.info("registration iteration %d fitted no camera: %s", it + 1, failed)
            failure = (failed, rendering, matches, use)
            break
        new = res.camera
        p_in, x_in = px_real[use][res.inliers], xyz[use][res.inliers]
        dist_mode = (
            ("full" if o.distortion == "full" else "k1k2") if res.distortion_fitted else "none"
        )
        # resect fits the principal point only where the inliers cover the image
        fit_pp = not pp_held and coverage_ok(p_in, np.ones(len(p_in), bool), W, H)
        held_back = not fit_pp or (o.distortion == "auto" and not res.distortion_fitted)
        if o.choose_intrinsics and o.distortion == "auto" and held_back and fine_stage:
            # the matches do not cover the image: do they determine the principal point
            # and k1, k2 anyway? the model with the lowest held-out error decides (in fine
            # iterations only: the first matches, against a rendering pixels off, are few
            # and may all lie in a far band that trades intrinsics for near-ground error)
            choice = choose_intrinsics(new, px_real[use], xyz[use], res.inliers, choice_settings)
            info["intrinsics_scores"] = choice.scores
            res = ResectionResult(
                choice.camera,
                choice.inliers,
                choice.rmse_px,
                reprojection_errors(choice.camera, px_real[use], xyz[use])[0],
                choice.dist_mode != "none",
            )
            new, dist_mode, fit_pp = res.camera, choice.dist_mode, choice.fit_pp
            p_in, x_in = px_real[use][res.inliers], xyz[use][res.inliers]
        info["intrinsics"] = model_name(dist_mode, fit_pp)
        info["principal_point_fitted"] = bool(fit_pp)
        held_all = heldout_errors(
            new,
            px_real[use],
            xyz[use],
            fit_mask=res.inliers,
            fit_focal=o.fit_focal,
            fit_pp=fit_pp,
            dist_mode=dist_mode,
            priors=priors,
            f_scale=max(0.5, o.ransac_px / 4),
        )
        held = held_all[res.inliers]
        h_med, h_p95_all = _stats(held_all)
        h_p95 = _stats(held)[1]
        sig = parameter_sigmas(
            new,
            p_in,
            x_in,
            {"none": 0, "k1k2": 2, "full": 5}[dist_mode],
            fit_focal=o.fit_focal,
            fit_pp=fit_pp,
        )
        # judged on the ground the matches determine: ground much nearer than every match
        # moves by pixels for a centimetre of the centre (warned about at the end)
        ch_med, ch_p95 = image_change_px(
            cam, new, _matched_depth_sample(_cloud_sample(rendering, seed=o.seed), new, x_in)
        )
        cover = match_coverage(p_in, W, H)
        info.update(
            {
                "inliers": res.n_inliers,
                "rmse_px": res.rmse_px,
                "heldout_median_px": h_med,
                "heldout_p95_px": h_p95,
                "heldout_p95_all_px": h_p95_all,
                "heldout_cell_p95_px": cell_percentile(px_real[use], held_all, W, H),
                "image_change_median_px": ch_med,
                "image_change_p95_px": ch_p95,
                "coverage": cover,
                "sigmas": sig,
                "centre_change_m": float(np.linalg.norm(new.C - cam.C)),
                "rotation_change_deg": rotation_angle_deg(new.R, cam.R),
                "focal_change_rel": float(new.focal_px / cam.focal_px - 1.0),
                "shift_px": _shift_px(cam, new, x_in),
                "distortion_fitted": res.distortion_fitted,
            }
        )
        converged = is_converged(
            (ch_med, ch_p95), (h_med, h_p95), o, fine_stage or not o.dense_step_px
        )
        info["converged"] = converged
        info["seconds"] = time.perf_counter() - t0
        history.append(info)
        log.info(
            "registration iteration %d: %d matches, %d inliers, RMSE %.2f px, held-out "
            "%.2f px (median of the %d checked pairs) / %.2f px (p95 of the inliers), image "
            "change %.3f / %.3f px",
            it + 1,
            len(matches),
            res.n_inliers,
            res.rmse_px,
            h_med,
            int(np.isfinite(held_all).sum()),
            h_p95,
            ch_med,
            ch_p95,
        )
        if progress is not None:
            progress(it + 1, n_max, info)
        candidates.append(
            {
                "info": info,
                "cam": new,
                "res": res,
                "matches": matches,
                "use": use,
                "px_real": px_real,
                "rendering": rendering,
                "held": held,
                "p_in": p_in,
                "x_in": x_in,
            }
        )
        cam = new
        if converged:
            break

    best = best_iteration(candidates)
    if best is None:
        assert failure is not None  # the loop ran at least once
        msg, rend_, m_, u_ = failure
        fail(msg, rend_, m_, u_)
    warnings_: list[str] = []
    if failure is not None:
        warnings_.append(
            f"registration stopped early ({failure[0]}); kept iteration {best['info']['k']}"
        )
    cam, res, info = best["cam"], best["res"], best["info"]
    problems = []
    if abs(cam.focal_px / approx.focal_px - 1) > o.max_focal_change:
        problems.append(f"focal length changed from {approx.focal_px:.0f} to {cam.focal_px:.0f} px")
    if np.linalg.norm(cam.C - approx.C) > o.max_centre_move_m:
        problems.append(
            f"camera centre moved {np.linalg.norm(cam.C - approx.C):.0f} m "
            f"(> {o.max_centre_move_m:.0f} m)"
        )
    if res.rmse_px > o.max_rmse_px:
        problems.append(f"RMSE {res.rmse_px:.1f} px > {o.max_rmse_px} px")
    if res.n_inliers < o.min_inliers:
        problems.append(f"{res.n_inliers} inliers < {o.min_inliers}")
    if not info["heldout_median_px"] <= o.max_heldout_px:
        problems.append(
            f"the camera misses matches it was not fitted to by "
            f"{info['heldout_median_px']:.2f} px (median, > max_heldout_px = "
            f"{o.max_heldout_px} px; 95th percentile "
            f"{info['heldout_p95_px']:.2f} px)"
        )
    if problems:
        # why the iterations ended before converging, when they did (a rendering that
        # left too few matches): the refusal is of an earlier iteration's camera
        stopped = f"; the iterations stopped early: {failure[0]}" if failure else ""
        fail(
            "; ".join(problems) + f" ({info['matches']} matches, {res.n_inliers} inliers, "
            f"iteration {info['k']}){stopped}",
            best["rendering"],
            best["matches"],
            best["use"],
            hint="give a better approximate camera (position / azimuth / pitch / focal "
            "length) or ground control points, mask the sky, foreground and areas "
            "that changed since the point cloud (image mask, moving zones), or try "
            f"another matcher (registration.matcher = {' | '.join(map(repr, METHODS))})",
        )
    if info["heldout_median_px"] > o.warn_heldout_median_px:
        warnings_.append(
            f"held-out reprojection error median {info['heldout_median_px']:.2f} "
            f"px > {o.warn_heldout_median_px} px: the camera fits its matches "
            "loosely and may be off by pixels away from them; a better "
            "approximate camera, another matcher, ground control points or a "
            "mask of changed areas may help"
        )
    if info["heldout_p95_px"] > o.warn_heldout_p95_px:
        warnings_.append(
            f"held-out reprojection error 95th percentile "
            f"{info['heldout_p95_px']:.1f} px > {o.warn_heldout_p95_px} px: the "
            "camera may be wrong away from its matches (see "
            "registration_residuals.png); a better approximate camera, ground "
            "control points or a mask of changed areas may help"
        )
    if info["coverage"] < COVERAGE_WARN:
        warnings_.append(
            f"matches cover only {info['coverage']:.0%} of the image "
            f"({COVERAGE_GRID[0]}x{COVERAGE_GRID[1]} cells): the camera is "
            "extrapolated elsewhere"
        )
    depth = match_depth(cam, best["x_in"], _cloud_sample(best["rendering"], seed=o.seed))
    if depth["nearer_ground_share"] > NEAR_GROUND_WARN_SHARE:
        near_m, match_m = depth["nearest_ground_m"], depth["match_range_m"][0]
        warnings_.append(
            f"{depth['nearer_ground_share']:.0%} of the visible ground is nearer than "
            f"{NEAR_GROUND_FACTOR:g}x the nearest matches ({match_m:.0f} m; the ground comes "
            f"to {near_m:.0f} m): the camera is extrapolated there and its error grows as "
            f"1 / range (x{match_m / max(near_m, 1e-3):.0f} at {near_m:.0f} m; a centre "
            f"error of 0.1 m moves that ground by {cam.focal_px * 0.1 / max(near_m, 1e-3):.1f}"
            " px); a denser point cloud of the foreground, ground control points there or a "
            "mask of the foreground help"
        )
    if not converged:
        last = history[-1]
        warnings_.append(
            f"not converged after {len(history)} iterations (last image change "
            f"{last.get('image_change_median_px', math.nan):.2f} px median, "
            f"{last.get('image_change_p95_px', math.nan):.2f} px p95); kept iteration "
            f"{info['k']}"
        )
    pp_shift = float(np.max(np.abs(cam.K[:2, 2] - approx.K[:2, 2])))
    if pp_shift > o.max_principal_point_shift_rel * max(W, H):
        warnings_.append(
            f"principal point moved {pp_shift:.0f} px from the approximate one "
            f"(> {o.max_principal_point_shift_rel:.0%} of the image)"
        )
    for w in warnings_:
        log.warning("registration: %s", w)

    # rendering from the kept camera, for back-projection and the diagnostics
    rendering = render(cloud, cam, **ropts)
    matches, use, px_real = best["matches"], best["use"], best["px_real"]
    if diag is not None:
        diag.mkdir(parents=True, exist_ok=True)
        sel = np.flatnonzero(use)[res.inliers]
        inl = np.zeros(len(matches), bool)
        inl[sel] = True
        try:
            _plot_matches(
                diag / "registration_matches.png",
                image,
                best["rendering"].image,
                matches,
                inl,
                title=f"{int(inl.sum())} inlier matches, RMSE {res.rmse_px:.2f} px",
            )
            _plot_residuals(
                diag / "registration_residuals.png",
                image,
                px_real[sel],
                res.residuals_px[res.inliers],
                res.rmse_px,
                heldout=best["held"],
            )
        except Exception as exc:
            log.warning("could not write registration diagnostics: %s", exc)
    # distortion fitted in this or an earlier iteration (then held where not covered)
    dist_fitted = bool(res.distortion_fitted or np.any(cam.dist))
    return RegistrationResult(
        cam,
        res.rmse_px,
        res.n_inliers,
        info["matches"],
        history,
        dist_fitted,
        rendering,
        converged,
        heldout_px={"median": info["heldout_median_px"], "p95": info["heldout_p95_px"]},
        coverage=info["coverage"],
        sigmas=info["sigmas"],
        warnings=warnings_,
        best_iteration=info["k"],
        match_depth=depth,
    )


def _match_rendering(
    image, features0, synthetic, synth_mask, method: str, o: RegistrationOptions
) -> Matches:
    """Matches of the real ``image`` (H, W, 3; its ``features0`` for ``method``) with the
    rendering ``synthetic`` (H, W, 3) inside ``synth_mask`` (H, W) bool, by ``method``."""
    return match_images(
        image,
        synthetic,
        method,
        mask1=synth_mask,
        max_keypoints=o.max_keypoints,
        features0=features0,
    )


@dataclass(frozen=True)
class _Pairs:
    """2D-3D pairs of one iteration's matches (M of them): ``geo`` (M,) passed the geometric
    check, ``xyz`` (M, 3) the assigned 3D point (project CRS, m; NaN: none), ``offset``
    (M, 2) px from the match to where the rendering has that point, ``use`` (M,) usable for
    the resection (geometric, assigned, outside the excluded zones), ``n_excluded``."""

    geo: np.ndarray
    xyz: np.ndarray
    offset: np.ndarray
    use: np.ndarray
    n_excluded: int


def _pairs(matches: Matches, rendering, cam: Camera, o: RegistrationOptions, excluded) -> _Pairs:
    """The 2D-3D pairs of ``matches`` (real image xy0 <-> rendering xy1): geometric check
    (``o.ransac_px``), 3D points of the rendering within ``o.max_assign_px``, none inside
    ``excluded`` (a shapely geometry in the project CRS, or None)."""
    geo = _geometric_filter(matches.xy0, matches.xy1, thr=o.ransac_px)
    xyz, offset = assign_points(rendering, cam, matches.xy1, max_assign_px=o.max_assign_px)
    use = geo & np.all(np.isfinite(xyz), axis=1)
    n_excluded = 0
    if excluded is not None and use.any():
        import shapely

        inside = np.zeros(len(use), bool)
        inside[use] = shapely.contains_xy(excluded, xyz[use, 0], xyz[use, 1])
        n_excluded = int(inside.sum())
        use &= ~inside
    return _Pairs(geo, xyz, offset, use, n_excluded)


def _union_polygons(polys):
    """None, one shapely geometry or a sequence of them -> one prepared geometry or None."""
    if polys is None:
        return None
    import shapely

    geoms = [polys] if hasattr(polys, "geom_type") else list(polys)
    geoms = [g for g in geoms if g is not None and not g.is_empty]
    if not geoms:
        return None
    for g in geoms:
        if g.geom_type not in ("Polygon", "MultiPolygon", "GeometryCollection"):
            raise InputError(
                f"exclude_polygons: expected polygons (E, N in the project CRS), "
                f"got a {g.geom_type}",
                key="exclude_polygons",
            )
    u = shapely.union_all(geoms)
    shapely.prepare(u)
    return u


def _erode(mask, r):
    """Erode the valid mask by r px (keypoints need geometry around them)."""
    from scipy.ndimage import binary_erosion

    return binary_erosion(mask, iterations=r) if r > 0 else mask


# ==== diagnostics =============================================================================
def _figure(w_in, h_in):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w_in, h_in), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _imshow(ax, img, width_px: int) -> None:
    """``img`` (H, W[, 3]) in its pixel coordinates, reduced by an integer factor to at most
    about ``width_px`` columns first (the figure's width: matplotlib spends seconds reducing
    a 4096 px canvas at draw time)."""
    h, w = img.shape[:2]
    f = max(1, math.ceil(w / width_px))
    small = cv2.resize(img, (w // f, h // f), interpolation=cv2.INTER_AREA) if f > 1 else img
    ax.imshow(small, extent=(-0.5, w - 0.5, h - 0.5, -0.5))


def _plot_matches(path, real, synth, matches, inliers, title="", max_lines=150):
    """Side-by-side real | synthetic image: match points, with up to ``max_lines`` lines each
    for inliers (green) and rejected matches (red)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = real.shape[:2]
    canvas = np.zeros((max(h, synth.shape[0]), w + synth.shape[1], 3), np.uint8)
    canvas[:h, :w] = real
    canvas[: synth.shape[0], w:] = synth
    fig = _figure(16, 16 * canvas.shape[0] / canvas.shape[1] + 0.5)
    ax = fig.add_axes([0, 0, 1, 0.95])
    _imshow(ax, canvas, 1600)
    ax.set_axis_off()
    if matches is not None and len(matches):
        inl = np.zeros(len(matches), bool) if inliers is None else np.asarray(inliers, bool)
        from matplotlib.collections import LineCollection

        rng = np.random.default_rng(0)
        for sel, colour, lw in ((~inl, "red", 0.4), (inl, "lime", 0.6)):
            idx = np.flatnonzero(sel)
            if len(idx) > max_lines:  # a readable subset of lines; every point as a dot
                idx = rng.choice(idx, max_lines, replace=False)
            if len(idx):
                seg = np.stack([matches.xy0[idx], matches.xy1[idx] + [w, 0]], axis=1)
                ax.add_collection(LineCollection(seg, colors=colour, linewidths=lw, alpha=0.8))
            if sel.any():
                ax.scatter(matches.xy0[sel, 0], matches.xy0[sel, 1], s=1.5, c=colour, lw=0)
                ax.scatter(matches.xy1[sel, 0] + w, matches.xy1[sel, 1], s=1.5, c=colour, lw=0)
    fig.suptitle(title[:200], fontsize=10)
    _save(fig, path)


def _plot_residuals(path, real, px, residuals, rmse, heldout=None):
    """Residual vectors (projected - observed, x50) on the real image; with ``heldout``
    ((N,) px, the held-out errors of the same points) the points are coloured by it."""
    fig = _figure(12, 12 * real.shape[0] / real.shape[1] + 0.5)
    ax = fig.add_axes([0, 0, 1, 0.95])
    _imshow(ax, real, 1200)
    ax.set_axis_off()
    extra = ""
    if len(px):
        ax.quiver(
            px[:, 0],
            px[:, 1],
            residuals[:, 0],
            -residuals[:, 1],
            color="yellow",
            angles="xy",
            scale_units="xy",
            scale=1 / 50.0,
            width=0.0015,
        )
        if heldout is not None and np.isfinite(heldout).any():
            h = np.asarray(heldout, float)
            ok = np.isfinite(h)
            sc = ax.scatter(
                px[ok, 0],
                px[ok, 1],
                c=np.clip(h[ok], 0, 3),
                s=3,
                cmap="magma",
                vmin=0,
                vmax=3,
                lw=0,
            )
            fig.colorbar(sc, ax=ax, fraction=0.03, pad=0.01, label="held-out error (px)")
            extra = (
                f"; held-out median {np.median(h[ok]):.2f} px, "
                f"p95 {np.percentile(h[ok], 95):.2f} px"
            )
    fig.suptitle(
        f"reprojection residuals x50 (RMSE {rmse:.2f} px, {len(px)} points{extra})", fontsize=10
    )
    _save(fig, path)


def _save(fig, path):
    """Write a figure atomically (a killed run never leaves half a PNG)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
