"""Camera resection: a pinhole camera fitted to pixel <-> world correspondences.

:func:`resect` fits pose, focal length, principal point and optional OpenCV distortion:
RANSAC (OpenCV PnP from an approximate camera and/or the P4Pf LO-RANSAC of
:mod:`.resection_ransac`), then robust Levenberg-Marquardt (``scipy`` ``least_squares``,
soft-L1 loss) alternating with inlier selection at a shrinking threshold. World points are
shifted to a local origin (the approximate camera centre, else their median) before any
float work. Used by the registration loop (:mod:`.registration`) and for ground control
points (:mod:`.gcps`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from .camera import Camera
from .camera_fit import (
    count_inliers,
    coverage_ok,
    distortion_plausible,
    refine_camera,
    reprojection_errors,
)
from .errors import InputError, RegistrationError
from .registration_options import DISTORTION_MODES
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
