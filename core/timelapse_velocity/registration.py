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
from .errors import InputError, RegistrationError
from .io_utils import atomic_path
from .matching import (
    METHODS,
    Matches,
    dense_matches_ncc,
    extract_features,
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
    feature_matches, dense_matches, geometric_inliers, assigned, inliers, rmse_px,
    heldout_median_px, heldout_p95_px, image_change_median_px, image_change_p95_px,
    coverage, sigmas, centre_change_m, rotation_change_deg, focal_change_rel, shift_px,
    converged, seconds). rendering: the rendering from the kept camera (reuse it for
    back-projection). converged: the last iteration met the convergence test (see
    :func:`register_camera`). heldout_px: {median, p95} spatially cross-validated
    reprojection error (px). coverage: share of 8x6 image cells with >= 3 inliers. sigmas:
    {rotation_deg, centre_m, focal_px, principal_point_px} (:func:`parameter_sigmas`).
    warnings: sentences for the run summary and the report.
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

    def quality(self) -> dict:
        """The camera-quality keys of camera.json: heldout_px {median, p95}, coverage,
        sigmas {rotation_deg, centre_m, focal_px, principal_point_px}, iterations (history),
        best_iteration, converged, warnings."""
        return _finite_or_none(
            {
                "heldout_px": dict(self.heldout_px),
                "coverage": float(self.coverage),
                "sigmas": dict(self.sigmas),
                "iterations": list(self.iterations),
                "best_iteration": int(self.best_iteration),
                "converged": bool(self.converged),
                "warnings": list(self.warnings),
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


# ==== camera parameter vector ==================================================================
class _Model:
    """Maps a parameter vector to a camera in local coordinates (origin ``origin``)."""

    def __init__(self, cam: Camera, origin, fit_focal, fit_pp, dist_mode):
        self.cam0 = cam
        self.origin = np.asarray(origin, float)
        self.fit_focal, self.fit_pp = fit_focal, fit_pp
        self.n_dist = {"none": 0, "k1k2": 2, "full": 5}[dist_mode]

    def pack(self, cam: Camera) -> np.ndarray:
        rvec = cv2.Rodrigues(cam.R)[0].ravel()
        x = [rvec, cam.C - self.origin]
        if self.fit_focal:
            x.append([cam.focal_px])
        if self.fit_pp:
            x.append(cam.K[:2, 2])
        if self.n_dist:
            x.append(cam.dist[: self.n_dist])
        return np.concatenate([np.asarray(v, float).ravel() for v in x])

    def unpack(self, x):
        rvec, c = x[:3], x[3:6]
        i = 6
        f = self.cam0.focal_px
        cx, cy = self.cam0.K[0, 2], self.cam0.K[1, 2]
        if self.fit_focal:
            f = x[i]
            i += 1
        if self.fit_pp:
            cx, cy = x[i], x[i + 1]
            i += 2
        if self.n_dist:
            dist = np.zeros(5)
            dist[: self.n_dist] = x[i : i + self.n_dist]
        else:  # distortion not fitted: the start camera's, held
            dist = np.asarray(self.cam0.dist, float).copy()
        return rvec, c, f, cx, cy, dist

    def camera(self, x) -> Camera:
        rvec, c, f, cx, cy, dist = self.unpack(x)
        K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        return Camera(
            self.cam0.width, self.cam0.height, K, cv2.Rodrigues(rvec)[0], c + self.origin, dist
        )

    def residuals(self, x, px, xyz_local):
        rvec, c, f, cx, cy, dist = self.unpack(x)
        R = cv2.Rodrigues(rvec)[0]
        pc = (xyz_local - c) @ R.T
        z = pc[:, 2]
        good = z > 1e-6
        zs = np.where(good, z, 1.0)
        xn, yn = pc[:, 0] / zs, pc[:, 1] / zs
        if np.any(dist):
            k1, k2, p1, p2, k3 = dist
            r2 = xn * xn + yn * yn
            rad = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2**3
            xd = xn * rad + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
            yd = yn * rad + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
        else:
            xd, yd = xn, yn
        res = np.column_stack([f * xd + cx - px[:, 0], f * yd + cy - px[:, 1]])
        res[~good] = 1e3
        return res


def _reproj_errors(cam: Camera, px, xyz):
    proj, depth = cam.project(xyz)
    res = proj - px
    res[~(depth > 0)] = 1e6
    return res, np.linalg.norm(res, axis=1)


def _count_inliers(cam, px, xyz, thr) -> int:
    return int(np.count_nonzero(_reproj_errors(cam, px, xyz)[1] < thr))


def _coverage_ok(
    px, inl, width, height, grid=4, min_per_cell=5, frac=0.7, min_cells_frac=0.5
) -> bool:
    """Do the inliers cover the image? On a ``grid`` x ``grid`` partition, a cell is covered
    with >= ``min_per_cell`` inliers; of the cells that hold >= ``min_per_cell``
    correspondences at all (sky and empty geometry cannot be covered), >= ``frac`` must be
    covered, and covered cells must be >= ``min_cells_frac`` of the grid."""

    def counts(p):
        gx = np.clip((p[:, 0] / width * grid).astype(int), 0, grid - 1)
        gy = np.clip((p[:, 1] / height * grid).astype(int), 0, grid - 1)
        return np.bincount(gy * grid + gx, minlength=grid * grid)

    if not np.any(inl):
        return False
    covered = np.count_nonzero(counts(px[inl]) >= min_per_cell)
    occupied = np.count_nonzero(counts(px) >= min_per_cell)
    return covered >= frac * occupied and covered >= min_cells_frac * grid * grid


def _distortion_plausible(cam: Camera) -> bool:
    """Radial mapping monotonic and within 25 % over the image diagonal."""
    k1, k2, p1, p2, k3 = cam.dist
    corners = np.array(
        [[0, 0], [cam.width - 1, 0], [0, cam.height - 1], [cam.width - 1, cam.height - 1]], float
    )
    rmax = np.max(np.linalg.norm((corners - cam.K[:2, 2]) / cam.focal_px, axis=1)) * 1.05
    r = np.linspace(0, rmax, 50)
    rd = r * (1 + k1 * r**2 + k2 * r**4 + k3 * r**6)
    return bool(
        np.all(np.diff(rd) > 0)
        and np.max(np.abs(rd[1:] / r[1:] - 1)) < 0.25
        and max(abs(p1), abs(p2)) < 0.05
    )


def _refine(
    cam,
    px,
    xyz_local,
    origin,
    inl,
    fit_focal,
    fit_pp,
    dist_mode,
    f_scale,
    priors=None,
    max_nfev=200,
):
    """LM (soft-L1) on the inliers. ``priors``: None or (values (3,) f, cx, cy in px,
    weights (3,) = prior_px_sigma / prior_sigma) -- Gaussian priors on the intrinsics,
    expressed as pseudo-observations of ``f_scale``-sized pixel residuals."""
    from scipy.optimize import least_squares

    model = _Model(cam, origin, fit_focal, fit_pp, dist_mode)
    x0 = model.pack(cam)
    p, X = px[inl], xyz_local[inl]

    def fun(x):
        r = model.residuals(x, p, X).ravel()
        if priors is None or not (fit_focal or fit_pp):
            return r
        _, _, f, cx, cy, _ = model.unpack(x)
        vals, w = priors
        extra = []
        if fit_focal:
            extra.append((f - vals[0]) * w[0])
        if fit_pp:
            extra += [(cx - vals[1]) * w[1], (cy - vals[2]) * w[2]]
        return np.concatenate([r, extra])

    sol = least_squares(
        fun, x0, method="trf", loss="soft_l1", f_scale=f_scale, x_scale="jac", max_nfev=max_nfev
    )
    return model.camera(sol.x)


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
        or _count_inliers(candidates[0], P_, X_ + origin, start_thr) < 0.5 * len(P_)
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
    candidates.sort(key=lambda c: -_count_inliers(c, P_, X_ + origin, start_thr))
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
    best: tuple | None = None
    for cam in candidates:
        if best is not None and best[1].sum() >= 0.5 * len(P_):
            break
        fitted = _robust_fit(
            cam,
            P_,
            X_,
            origin,
            ransac_px,
            start_thr,
            fit_focal,
            fit_principal_point,
            distortion,
            width,
            height,
            priors,
        )
        if best is None or (fitted[1].sum(), -fitted[2]) > (best[1].sum(), -best[2]):
            best = fitted
    assert best is not None  # candidates is not empty
    cam, inl_ok, rmse, dist_fitted = best
    inliers = np.zeros(len(px), bool)
    inliers[np.flatnonzero(ok)] = inl_ok
    res_all = np.full((len(px), 2), np.nan)
    res_all[ok] = _reproj_errors(cam, px[ok], xyz[ok])[0]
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


def _robust_fit(
    cam,
    P_,
    X_,
    origin,
    ransac_px,
    start_thr,
    fit_focal,
    fit_pp,
    distortion,
    width,
    height,
    priors=None,
):
    """Alternate LM refinement and inlier selection with a threshold shrinking to ransac_px."""
    X_world = X_ + origin
    _, err = _reproj_errors(cam, P_, X_world)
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
        fit_pp = fit_pp_wanted and _coverage_ok(P_, inl, width, height)
        cam = _refine(
            cam,
            P_,
            X_,
            origin,
            inl,
            fit_focal,
            fit_pp,
            dist_mode,
            f_scale=max(0.5, thr / 4),
            priors=priors,
        )
        _, err = _reproj_errors(cam, P_, X_world)
        thr = max(ransac_px, thr / 2)
        inl = err < thr
        if distortion == "auto" and dist_mode == "none" and trials < 4 and inl.sum() >= 12:
            # try k1, k2: keep them when they explain clearly more points (the inlier set of
            # a distortion-free model may still miss the image border) or when they cover it
            # the trial uses every point within 8x the threshold: a distortion-free model
            # rejects the image border, which is where k1, k2 show
            trials += 1
            wide = err < 8.0 * max(thr, ransac_px * 2)
            trial = _refine(
                cam,
                P_,
                X_,
                origin,
                wide,
                fit_focal,
                fit_pp,
                "k1k2",
                f_scale=max(0.5, thr / 2),
                priors=priors,
            )
            t_inl = _reproj_errors(trial, P_, X_world)[1] < thr
            if _distortion_plausible(trial) and (
                t_inl.sum() > 1.05 * inl.sum()
                or (t_inl.sum() >= inl.sum() and _coverage_ok(P_, t_inl, width, height))
            ):
                cam, dist_mode, inl = trial, "k1k2", t_inl
                prev = None
                continue
        key = inl.tobytes()
        if thr == ransac_px and key == prev:
            break
        prev = key
    if dist_mode == "k1k2" and distortion == "auto":
        if _coverage_ok(P_, inl, width, height):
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
                cam = _refine(
                    cam,
                    P_,
                    X_,
                    origin,
                    inl,
                    fit_focal,
                    False,
                    "none",
                    f_scale=max(0.5, ransac_px / 4),
                    priors=priors,
                )
                _, err = _reproj_errors(cam, P_, X_world)
                inl = err < ransac_px
    elif distortion in ("k1k2", "full"):
        dist_fitted = True
    if distortion == "auto" and not dist_fitted:
        log.info(
            "distortion not fitted: inliers do not cover >= 70%% of a 4x4 grid "
            "with >= 5 points each (or no gain); kept the start camera's k1, k2 (or zero)"
        )
    _, err = _reproj_errors(cam, P_, X_world)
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
#: spatial folds of the held-out error (a 4x4 grid of image cells in 4 interleaved folds)
HELDOUT_FOLDS = 4


def _cloud_sample(rendering, n: int = 5000, seed: int = 0) -> np.ndarray:
    """(<= n, 3) world XYZ of a random subsample of the rendered (visible) pixels."""
    valid = np.asarray(rendering.valid, bool)
    xyz = np.asarray(rendering.xyz)[valid].astype(float)
    xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
    if len(xyz) > n:
        xyz = xyz[np.random.default_rng(seed).choice(len(xyz), n, replace=False)]
    return xyz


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


def _spatial_folds(px, width, height, k=HELDOUT_FOLDS) -> np.ndarray:
    """Fold index (N,) of each pixel: a 4x4 grid of cells, cell (gx, gy) in fold
    (gx + 2 gy) mod k, so every fold holds cells in several rows and columns."""
    gx = np.clip((px[:, 0] / width * 4).astype(int), 0, 3)
    gy = np.clip((px[:, 1] / height * 4).astype(int), 0, 3)
    return (gx + 2 * gy) % k


def heldout_errors(
    cam: Camera,
    px,
    xyz,
    *,
    fit_mask=None,
    fit_focal: bool,
    fit_pp: bool,
    dist_mode: str,
    priors=None,
    k: int = HELDOUT_FOLDS,
    f_scale: float = 0.5,
) -> np.ndarray:
    """Spatially cross-validated reprojection errors (N,) px of the correspondences
    ``px`` (N, 2) <-> ``xyz`` (N, 3, world): for each of ``k`` folds of image cells
    (:func:`_spatial_folds`), the camera is refitted (from ``cam``, same free parameters) to
    the points of the other folds that are in ``fit_mask`` ((N,) bool, the inliers; default
    all) and evaluated on *every* point of the fold, inlier or not: what the camera predicts
    where it was not fitted. NaN where a fold could not be fitted (< 6 training points)."""
    px = np.asarray(px, float).reshape(-1, 2)
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    fit_mask = np.ones(len(px), bool) if fit_mask is None else np.asarray(fit_mask, bool)
    out = np.full(len(px), np.nan)
    if len(px) < 12:
        return out
    folds = _spatial_folds(px, cam.width, cam.height, k)
    origin = cam.C.copy()
    X_ = xyz - origin
    for f in range(k):
        test = folds == f
        train = ~test & fit_mask
        if not test.any() or train.sum() < 6:
            continue
        fc = _refine(
            cam,
            px,
            X_,
            origin,
            train,
            fit_focal,
            fit_pp,
            dist_mode,
            f_scale,
            priors=priors,
            max_nfev=50,
        )
        out[test] = _reproj_errors(fc, px[test], xyz[test])[1]
    return out


def parameter_sigmas(
    cam: Camera, px, xyz, n_dist: int = 0, fit_focal: bool = True, fit_pp: bool = True
) -> dict:
    """One-sigma uncertainties of the camera parameters from the Jacobian at the solution:
    Cov = (J^T J)^-1 * s^2, s^2 = sum(r^2) / (2N - p), over the correspondences ``px`` (N, 2)
    <-> ``xyz`` (N, 3, world) with every intrinsic free (focal length, principal point and the
    first ``n_dist`` distortion coefficients), without priors: what the matches alone
    determine. Rotation, centre and focal length sigmas are those of the fitted parameter set
    (``fit_focal``, ``fit_pp``: held parameters are fixed); the principal point's is with it
    free (is it determined by the matches?). Returns {rotation_deg (sqrt of the trace of the
    small-rotation covariance), centre_m (idem for the centre), focal_px (0 when held),
    principal_point_px (the larger of cx, cy)}; inf when the normal matrix is singular.
    Optimistic when residuals are correlated (neighbouring dense matches)."""
    px = np.asarray(px, float).reshape(-1, 2)
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    n_p = 9 + n_dist
    inf = {
        "rotation_deg": math.inf,
        "centre_m": math.inf,
        "focal_px": math.inf,
        "principal_point_px": math.inf,
    }
    if 2 * len(px) <= n_p:
        return inf

    def res(dx):
        R = cv2.Rodrigues(np.asarray(dx[:3], float))[0] @ cam.R
        K = cam.K.copy()
        K[0, 0] = K[1, 1] = cam.focal_px + dx[6]
        K[0, 2] += dx[7]
        K[1, 2] += dx[8]
        dist = cam.dist.copy()
        dist[:n_dist] += dx[9 : 9 + n_dist]
        c = Camera(cam.width, cam.height, K, R, cam.C + dx[3:6], dist)
        return (c.project(xyz)[0] - px).ravel()

    steps = np.array([1e-6] * 3 + [1e-3] * 3 + [1e-2] * 3 + [1e-6] * n_dist)
    r0 = res(np.zeros(n_p))
    J = np.empty((len(r0), n_p))
    for i in range(n_p):
        d = np.zeros(n_p)
        d[i] = steps[i]
        J[:, i] = (res(d) - res(-d)) / (2 * steps[i])
    s2 = float(np.sum(r0**2) / max(1, len(r0) - n_p))
    N = J.T @ J
    free = np.ones(n_p, bool)
    free[6] = fit_focal
    free[7:9] = fit_pp
    try:
        var_all = np.clip(np.diag(np.linalg.inv(N)) * s2, 0, None)
        sub = np.linalg.inv(N[np.ix_(free, free)]) * s2
    except np.linalg.LinAlgError:
        return inf
    var = np.zeros(n_p)
    var[free] = np.clip(np.diag(sub), 0, None)
    return {
        "rotation_deg": float(np.degrees(np.sqrt(var[:3].sum()))),
        "centre_m": float(np.sqrt(var[3:6].sum())),
        "focal_px": float(np.sqrt(var[6])),
        "principal_point_px": float(np.sqrt(max(var_all[7], var_all[8]))),
    }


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
    pixels) between this iteration's camera and the previous one has median <
    ``converge_median_px`` and 95th percentile < ``converge_p95_px`` (and the iteration used
    dense matches, unless disabled); the loop stops there, before ``iterations`` if it can,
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
            matches = match_images(
                image,
                rendering.image,
                o.matcher,
                mask1=synth_mask,
                max_keypoints=o.max_keypoints,
                features0=features0,
            )
        n_feature = len(matches)
        n_dense = 0
        if o.dense_step_px and history and history[-1].get("rmse_px", math.inf) < 1.5:
            dm = dense_matches_ncc(
                image,
                rendering.image,
                mask0=mask,
                mask1=synth_mask,
                step=int(o.dense_step_px),
                min_ncc=o.dense_min_ncc,
            )
            n_dense = len(dm)
            matches = Matches(
                np.vstack([matches.xy0, dm.xy0]),
                np.vstack([matches.xy1, dm.xy1]),
                np.concatenate([matches.score, dm.score]),
            )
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
        px_real = matches.xy0 - offset  # where the real image sees the assigned 3D point
        info: dict[str, Any] = {
            "k": it + 1,
            "iteration": it + 1,
            "matches": len(matches),
            "feature_matches": n_feature,
            "guided": bool(fine),
            "dense_matches": n_dense,
            "geometric_inliers": int(geo.sum()),
            "assigned": int(use.sum()),
            "excluded_zone": n_excluded,
        }
        if use.sum() < o.min_inliers:
            history.append(info)
            failure = (
                f"iteration {it + 1}: {len(matches)} matches, {int(geo.sum())} pass the "
                f"geometric check, {int(use.sum())} have 3D points (< min_inliers="
                f"{o.min_inliers})",
                rendering,
                matches,
                use,
            )
            break
        pp_held = not o.fit_principal_point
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
                # the principal point ran off with the rotation (a narrow band of matches):
                # hold it at the approximate camera's
                pp_held = True
                start = cam.copy()
                start.K[:2, 2] = approx.K[:2, 2]
                res = fit(start, fit_principal_point=False)
        except RegistrationError as exc:
            history.append(info)
            failure = (f"iteration {it + 1}: {exc}", rendering, matches, use)
            break
        new = res.camera
        p_in, x_in = px_real[use][res.inliers], xyz[use][res.inliers]
        dist_mode = (
            ("full" if o.distortion == "full" else "k1k2") if res.distortion_fitted else "none"
        )
        # resect fits the principal point only where the inliers cover the image
        fit_pp = not pp_held and _coverage_ok(p_in, np.ones(len(p_in), bool), W, H)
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
        ch_med, ch_p95 = image_change_px(cam, new, _cloud_sample(rendering, seed=o.seed))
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
        converged = (
            (n_dense > 0 or not o.dense_step_px)
            and ch_med < o.converge_median_px
            and ch_p95 < o.converge_p95_px
        )
        info["converged"] = converged
        info["seconds"] = time.perf_counter() - t0
        history.append(info)
        log.info(
            "registration iteration %d: %d matches, %d inliers, RMSE %.2f px, held-out "
            "%.2f / %.2f px (median / p95), image change %.3f / %.3f px",
            it + 1,
            len(matches),
            res.n_inliers,
            res.rmse_px,
            h_med,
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
        fail(
            "; ".join(problems) + f" ({info['matches']} matches, {res.n_inliers} inliers, "
            f"iteration {info['k']})",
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
    )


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
    ax.imshow(canvas)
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
    ax.imshow(real)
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
