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

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import Camera, rotation_angle_deg
from .errors import InputError, RegistrationError
from .resection_ransac import RansacOptions, ransac_camera

log = logging.getLogger(__name__)

DISTORTION_MODES = ("none", "auto", "k1k2", "full")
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

    camera: registered Camera. rmse_px / n_inliers / n_matches: of the last iteration.
    iterations: one dict per iteration (matches, geometric_inliers, assigned, inliers,
    rmse_px, centre_change_m, rotation_change_deg, focal_change_rel, shift_px, seconds).
    rendering: the rendering from the *final* camera (reuse it for back-projection).
    converged: the last iteration met the convergence test (see :func:`register_camera`).
    """

    camera: Camera
    rmse_px: float
    n_inliers: int
    n_matches: int
    iterations: list = field(default_factory=list)
    distortion_fitted: bool = False
    rendering: object = None
    converged: bool = False


# ==== camera parameter vector ==================================================================
class _Model:
    """Maps a parameter vector to a camera in local coordinates (origin ``origin``)."""

    def __init__(self, cam: Camera, origin, fit_focal, fit_pp, dist_mode):
        self.cam0 = cam
        self.origin = np.asarray(origin, float)
        self.fit_focal, self.fit_pp = fit_focal, fit_pp
        self.n_dist = {"none": 0, "k1k2": 2, "full": 5}[dist_mode]

    def pack(self, cam: Camera) -> np.ndarray:
        import cv2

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
        dist = np.zeros(5)
        if self.n_dist:
            dist[: self.n_dist] = x[i:i + self.n_dist]
        return rvec, c, f, cx, cy, dist

    def camera(self, x) -> Camera:
        import cv2

        rvec, c, f, cx, cy, dist = self.unpack(x)
        K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        return Camera(self.cam0.width, self.cam0.height, K, cv2.Rodrigues(rvec)[0],
                      c + self.origin, dist)

    def residuals(self, x, px, xyz_local):
        import cv2

        rvec, c, f, cx, cy, dist = self.unpack(x)
        R = cv2.Rodrigues(rvec)[0]
        pc = (xyz_local - c) @ R.T
        z = pc[:, 2]
        good = z > 1e-6
        zs = np.where(good, z, 1.0)
        xn, yn = pc[:, 0] / zs, pc[:, 1] / zs
        if self.n_dist:
            k1, k2, p1, p2, k3 = dist
            r2 = xn * xn + yn * yn
            rad = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 ** 3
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


def _coverage_ok(px, inl, width, height, grid=4, min_per_cell=5, frac=0.7,
                 min_cells_frac=0.5) -> bool:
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
    corners = np.array([[0, 0], [cam.width - 1, 0], [0, cam.height - 1],
                        [cam.width - 1, cam.height - 1]], float)
    rmax = np.max(np.linalg.norm((corners - cam.K[:2, 2]) / cam.focal_px, axis=1)) * 1.05
    r = np.linspace(0, rmax, 50)
    rd = r * (1 + k1 * r ** 2 + k2 * r ** 4 + k3 * r ** 6)
    return bool(np.all(np.diff(rd) > 0) and np.max(np.abs(rd[1:] / r[1:] - 1)) < 0.25
                and max(abs(p1), abs(p2)) < 0.05)


def _refine(cam, px, xyz_local, origin, inl, fit_focal, fit_pp, dist_mode, f_scale,
            priors=None):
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

    sol = least_squares(fun, x0, method="trf", loss="soft_l1", f_scale=f_scale,
                        x_scale="jac", max_nfev=200)
    return model.camera(sol.x)


# ==== resection ==============================================================================
def resect(px, xyz, approx: Camera | None = None, *, width: int | None = None,
           height: int | None = None, ransac_px: float = 2.0, fit_focal: bool = True,
           fit_principal_point: bool = True, distortion: str = "none", min_inliers: int = 6,
           prior: Camera | None | str = "approx", focal_sigma_rel: float = 0.1,
           principal_point_sigma_rel: float = 0.05, seed: int = 0,
           ransac: RansacOptions | None = None) -> ResectionResult:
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
    import cv2

    try:
        px = np.asarray(px, float).reshape(-1, 2)
        xyz = np.asarray(xyz, float).reshape(-1, 3)
    except (TypeError, ValueError) as exc:
        raise InputError(f"resect: expected pixels (N, 2) and world points (N, 3) as numbers: "
                         f"{exc}") from None
    if len(px) != len(xyz):
        raise InputError(f"expected as many pixels as world points, got {len(px)} and {len(xyz)}")
    if distortion not in DISTORTION_MODES:
        raise InputError(f"expected distortion in {DISTORTION_MODES}, got {distortion!r}",
                         key="registration.distortion")
    with np.errstate(invalid="ignore"):  # NaN, inf and absurd magnitudes: not valid pairs
        ok = (np.all(np.abs(px) < MAX_ABS_PX, axis=1)
              & np.all(np.abs(xyz) < MAX_ABS_WORLD_M, axis=1))
    if approx is not None:
        width = approx.width if width is None else width
        height = approx.height if height is None else height
    if width is None or height is None:
        raise InputError("resect: give width and height (or an approximate camera)")
    if not (int(width) > 0 and int(height) > 0):
        raise InputError(f"resect: expected a positive image size, got {width}x{height} px")
    if approx is None and not (fit_focal and fit_principal_point):
        raise InputError("resect: fit_focal=False / fit_principal_point=False need an "
                         "approximate camera that holds the fixed values")
    n_ok = int(ok.sum())
    n_need = max(6 if approx is None else 4, min_inliers)
    if n_ok < n_need:
        raise RegistrationError(f"resection needs at least {n_need} valid 2D-3D "
                                f"correspondences, got {n_ok}")
    n_distinct = len(np.unique(xyz[ok], axis=0))
    if n_distinct < n_need:
        raise RegistrationError(f"resection needs at least {n_need} distinct world points, "
                                f"got {n_distinct} among {n_ok} correspondences")
    spread = np.linalg.svd(xyz[ok] - xyz[ok].mean(axis=0), compute_uv=False)
    if spread[1] <= 1e-6 * spread[0]:
        raise RegistrationError(f"resection: the {n_ok} world points lie on one line; a "
                                "camera needs points spread over an area")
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
                X_.astype(np.float64), P_.astype(np.float64), K0, approx.dist, rvec0.copy(),
                tvec0.reshape(3, 1).copy(), useExtrinsicGuess=True, iterationsCount=1000,
                reprojectionError=float(start_thr), confidence=0.999,
                flags=cv2.SOLVEPNP_ITERATIVE)
        except cv2.error:
            okp = False
        if okp:
            R = cv2.Rodrigues(rvec)[0]
            candidates.append(Camera(width, height, K0, R, -R.T @ tvec.ravel() + origin,
                                     approx.dist.copy()))
        candidates.append(approx.copy())
    if len(P_) >= 6 and (approx is None or not candidates
                         or _count_inliers(candidates[0], P_, X_ + origin, start_thr) < 0.5 * len(P_)):
        # P4Pf LO-RANSAC (principal point: the approximate camera's or the image centre)
        found = ransac_camera(P_, X_, width, height, 2.0 * ransac_px, origin=origin,
                              approx=approx, fit_focal=fit_focal or approx is None, seed=seed,
                              options=ransac)
        if found is not None:
            cam = found.camera
            cam.dist = approx.dist.copy() if approx is not None else np.zeros(5)
            candidates.append(cam)
    if not candidates:
        raise RegistrationError(f"resection found no initial camera from {len(P_)} "
                                "correspondences (RANSAC found no camera with >= 6 inliers); "
                                "give an approximate camera or check the pairs")

    # robust-fit the candidates, most initial inliers first; stop once one keeps >= 50 %
    candidates.sort(key=lambda c: -_count_inliers(c, P_, X_ + origin, start_thr))
    prior_cam = approx if isinstance(prior, str) and prior == "approx" else prior
    priors = None
    if prior_cam is not None:
        sig_px = max(0.5, ransac_px / 4)
        sig_f = focal_sigma_rel * prior_cam.focal_px
        sig_c = principal_point_sigma_rel * max(width, height)
        priors = (np.array([prior_cam.focal_px, prior_cam.K[0, 2], prior_cam.K[1, 2]]),
                  np.array([sig_px / sig_f, sig_px / sig_c, sig_px / sig_c]))
    best = None
    for cam in candidates:
        if best is not None and best[1].sum() >= 0.5 * len(P_):
            break
        fitted = _robust_fit(cam, P_, X_, origin, ransac_px, start_thr, fit_focal,
                             fit_principal_point, distortion, width, height, priors)
        if best is None or (fitted[1].sum(), -fitted[2]) > (best[1].sum(), -best[2]):
            best = fitted
    cam, inl_ok, rmse, dist_fitted = best
    inliers = np.zeros(len(px), bool)
    inliers[np.flatnonzero(ok)] = inl_ok
    res_all = np.full((len(px), 2), np.nan)
    res_all[ok] = _reproj_errors(cam, px[ok], xyz[ok])[0]
    if inliers.sum() < min_inliers:
        raise RegistrationError(f"resection kept {int(inliers.sum())} inliers of {len(px)} "
                                f"correspondences (< {min_inliers}) at {ransac_px} px")
    if inliers.sum() < LOW_INLIER_SHARE * n_ok:
        log.warning("resection: only %d of %d valid 2D-3D pairs (%.0f %%) fit the camera "
                    "within %.1f px (< %.0f %%): check the pairs (sky, foreground, moving "
                    "ground) or give an approximate camera", int(inliers.sum()), n_ok,
                    100.0 * inliers.sum() / n_ok, ransac_px, 100 * LOW_INLIER_SHARE)
    return ResectionResult(cam, inliers, rmse, res_all, dist_fitted)


def _robust_fit(cam, P_, X_, origin, ransac_px, start_thr, fit_focal, fit_pp, distortion,
                width, height, priors=None):
    """Alternate LM refinement and inlier selection with a threshold shrinking to ransac_px."""
    X_world = X_ + origin
    _, err = _reproj_errors(cam, P_, X_world)
    thr = start_thr
    inl = err < thr
    dist_mode = "none" if distortion in ("none", "auto") else distortion
    cam = cam.copy()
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
        cam = _refine(cam, P_, X_, origin, inl, fit_focal, fit_pp, dist_mode,
                      f_scale=max(0.5, thr / 4), priors=priors)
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
            trial = _refine(cam, P_, X_, origin, wide, fit_focal, fit_pp, "k1k2",
                            f_scale=max(0.5, thr / 2), priors=priors)
            t_inl = _reproj_errors(trial, P_, X_world)[1] < thr
            if _distortion_plausible(trial) and (
                    t_inl.sum() > 1.05 * inl.sum()
                    or (t_inl.sum() >= inl.sum() and _coverage_ok(P_, t_inl, width, height))):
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
            # which would absorb it) are not determined -> zero / the prior's value
            cam = cam.copy()
            cam.dist[:] = 0.0
            if priors is not None:
                cam.K[0, 2], cam.K[1, 2] = priors[0][1], priors[0][2]
            for _ in range(3):
                cam = _refine(cam, P_, X_, origin, inl, fit_focal, False, "none",
                              f_scale=max(0.5, ransac_px / 4), priors=priors)
                _, err = _reproj_errors(cam, P_, X_world)
                inl = err < ransac_px
    elif distortion in ("k1k2", "full"):
        dist_fitted = True
    if distortion == "auto" and not dist_fitted:
        log.info("distortion not fitted: inliers do not cover >= 70%% of a 4x4 grid "
                 "with >= 5 points each (or no gain); kept zero")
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
    import cv2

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


# ==== the registration loop ==================================================================
def register_camera(image, cloud, approx: Camera, *, matcher: str = "sift", iterations: int = 3,
                    max_assign_px: float = 2.5, distortion: str = "auto", mask=None,
                    diag_dir=None, min_inliers: int = 30, ransac_px: float = 2.0,
                    max_keypoints: int = 4096, max_focal_change: float = 0.3,
                    max_centre_move_m: float = 200.0, max_rmse_px: float = 10.0,
                    max_final_shift_px: float = 3.0, max_principal_point_shift_rel: float = 0.05,
                    fit_focal: bool = True,
                    fit_principal_point: bool = True, render_options: dict | None = None,
                    exclude_polygons=None, seed: int = 0, dense_step_px: int = 8,
                    dense_min_ncc: float = 0.6, converge_rotation_deg: float = 0.01,
                    converge_centre_m: float = 0.05, max_extra_iterations: int = 5,
                    max_final_rotation_deg: float = 0.02, max_final_centre_m: float = 0.2
                    ) -> RegistrationResult:
    """Register ``image`` to the point cloud, starting from ``approx``.

    image: (H, W, 3) uint8 RGB of the reference frame (H, W = approx.height, approx.width).
    cloud: PointCloud in the project CRS. mask: (H, W) bool, True where the real image may be
    matched (False on the text banner and sky). Each iteration renders the cloud from the
    current camera (:func:`timelapse_velocity.render.render`), matches (``matcher``: "sift" |
    "lightglue" | "xfeat") real vs synthetic (synthetic mask: valid geometry), filters the
    matches by a fundamental-matrix RANSAC, assigns 3D points and calls :func:`resect` (pose,
    focal length, principal point, distortion per ``distortion``: "auto" | "none" | "k1k2" |
    "full", see :func:`resect`). Convergence: an iteration that used dense matches (unless
    ``dense_step_px`` is 0) and
    changed the rotation by < ``converge_rotation_deg`` and the centre by <
    ``converge_centre_m``; the loop stops there (even before ``iterations``), and goes on
    past ``iterations`` (up to ``max_extra_iterations`` more) while not converged: principal
    point, pitch and centre trade against each other in a narrow view, so the pose may still
    drift by 0.1 deg while the image moves by < 0.1 px. ``diag_dir``: diagnostic PNGs
    (``registration_matches.png``, ``registration_residuals.png``). ``render_options``: passed
    to ``render()``. fit_focal / fit_principal_point: passed to :func:`resect`.
    exclude_polygons: optional shapely (Multi)Polygon or sequence of them in the project CRS
    (E, N); matches whose 3D point falls inside are not used for the resection. Pass the
    *moving* zones: the point cloud shows moving ground where it was at the survey date, not
    at the reference frame, so those matches are biased by the displacement since then
    (on the sample scene ~5 px, enough to tilt the camera by 0.3 deg).
    seed: seeds OpenCV's RNG (RANSAC) and resect's DLT RANSAC: reproducible results.
    dense_step_px: once the previous iteration's inlier RMSE is < 1.5 px (the new rendering
    agrees with the image to ~1 px), add dense NCC
    matches on a grid of this step (:func:`timelapse_velocity.matching.dense_matches_ncc`,
    17 px patches, +-3 px search, peak NCC >= ``dense_min_ncc``) to the feature matches:
    ~5x more and ~2x better localised correspondences, which pin down the principal point /
    rotation trade-off. 0 disables.

    Raises RegistrationError (and writes ``registration_failed.png`` into ``diag_dir``) when
    fewer than ``min_inliers`` inliers remain, the focal length changes by more than
    ``max_focal_change`` (relative), the centre moves more than ``max_centre_move_m``, the
    RMSE exceeds ``max_rmse_px``, the principal point moves by more than
    ``max_principal_point_shift_rel`` of the image size, or the loop did not converge (the
    last iteration still moved the image by more than ``max_final_shift_px``, rotated the
    camera by more than ``max_final_rotation_deg`` or moved it by more than
    ``max_final_centre_m``).
    """
    from .matching import match_images
    from .render import render

    image = np.asarray(image)
    if image.ndim != 3 or image.shape[:2] != (approx.height, approx.width):
        raise InputError(f"expected an image of {approx.width}x{approx.height} px (the "
                         f"camera size), got shape {image.shape}")
    if distortion not in DISTORTION_MODES:
        raise InputError(f"expected distortion in {DISTORTION_MODES}, got {distortion!r}",
                         key="camera.distortion")
    import cv2

    cv2.setRNGSeed(int(seed))
    ropts = dict(render_options or {})
    diag = Path(diag_dir) if diag_dir is not None else None
    excluded = _union_polygons(exclude_polygons)
    cam = approx.copy()
    history: list[dict] = []
    last = None
    dist_fitted = False
    rendering = None

    def fail(msg, rendering_, matches_=None, inl_=None):
        hint = ("try a better approximate camera (position / azimuth / pitch / focal length), "
                "ground control points, or another matcher (matcher='lightglue' or 'sift')")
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
    for it in range(int(iterations) + max(0, int(max_extra_iterations))):
        t0 = time.perf_counter()
        rendering = render(cloud, cam, **ropts)
        valid = np.asarray(rendering.valid, bool)
        if valid.sum() < 100:
            fail(f"iteration {it + 1}: the point cloud is (almost) not visible from the "
                 f"camera ({int(valid.sum())} rendered pixels)", rendering)
        synth_mask = _erode(valid, 2)
        matches = match_images(image, rendering.image, matcher, mask0=mask, mask1=synth_mask,
                               max_keypoints=max_keypoints)
        n_feature = len(matches)
        n_dense = 0
        if dense_step_px and history and history[-1].get("rmse_px", math.inf) < 1.5:
            from .matching import Matches, dense_matches_ncc

            dm = dense_matches_ncc(image, rendering.image, mask0=mask, mask1=synth_mask,
                                   step=int(dense_step_px), min_ncc=dense_min_ncc)
            n_dense = len(dm)
            matches = Matches(np.vstack([matches.xy0, dm.xy0]), np.vstack([matches.xy1, dm.xy1]),
                              np.concatenate([matches.score, dm.score]))
        geo = _geometric_filter(matches.xy0, matches.xy1, thr=ransac_px)
        xyz, offset = assign_points(rendering, cam, matches.xy1, max_assign_px=max_assign_px)
        use = geo & np.all(np.isfinite(xyz), axis=1)
        n_excluded = 0
        if excluded is not None and use.any():
            import shapely

            inside = np.zeros(len(use), bool)
            inside[use] = shapely.contains_xy(excluded, xyz[use, 0], xyz[use, 1])
            n_excluded = int(inside.sum())
            use &= ~inside
        px_real = matches.xy0 - offset  # where the real image sees the assigned 3D point
        info = {"iteration": it + 1, "matches": len(matches), "feature_matches": n_feature,
                "dense_matches": n_dense, "geometric_inliers": int(geo.sum()),
                "assigned": int(use.sum()), "excluded_zone": n_excluded}
        if use.sum() < min_inliers:
            history.append(info)
            fail(f"iteration {it + 1}: {len(matches)} matches, {int(geo.sum())} pass the "
                 f"geometric check, {int(use.sum())} have 3D points (< min_inliers="
                 f"{min_inliers})", rendering, matches, use)
        try:
            res = resect(px_real[use], xyz[use], cam, ransac_px=ransac_px,
                         distortion=distortion, min_inliers=min_inliers, fit_focal=fit_focal,
                         fit_principal_point=fit_principal_point, prior=approx, seed=seed)
        except RegistrationError as exc:
            history.append(info)
            fail(f"iteration {it + 1}: {exc}", rendering, matches, use)
        new = res.camera
        info.update({
            "inliers": res.n_inliers, "rmse_px": res.rmse_px,
            "centre_change_m": float(np.linalg.norm(new.C - cam.C)),
            "rotation_change_deg": rotation_angle_deg(new.R, cam.R),
            "focal_change_rel": float(new.focal_px / cam.focal_px - 1.0),
            "shift_px": _shift_px(cam, new, xyz[use][res.inliers]),
            "distortion_fitted": res.distortion_fitted,
            "seconds": time.perf_counter() - t0,
        })
        history.append(info)
        log.info("registration iteration %d: %s", it + 1, info)
        last = (matches, use, res, px_real, rendering)
        dist_fitted = res.distortion_fitted
        cam = new
        converged = ((n_dense > 0 or not dense_step_px)
                     and info["rotation_change_deg"] < converge_rotation_deg
                     and info["centre_change_m"] < converge_centre_m)
        info["converged"] = converged
        if converged:
            break

    matches, use, res, px_real, matched_rendering = last
    final = history[-1]
    problems = []
    if abs(cam.focal_px / approx.focal_px - 1) > max_focal_change:
        problems.append(f"focal length changed from {approx.focal_px:.0f} to {cam.focal_px:.0f} px")
    if np.linalg.norm(cam.C - approx.C) > max_centre_move_m:
        problems.append(f"camera centre moved {np.linalg.norm(cam.C - approx.C):.0f} m "
                        f"(> {max_centre_move_m:.0f} m)")
    pp_shift = float(np.max(np.abs(cam.K[:2, 2] - approx.K[:2, 2])))
    if pp_shift > max_principal_point_shift_rel * max(cam.width, cam.height):
        problems.append(f"principal point moved {pp_shift:.0f} px from the approximate one "
                        f"(> {max_principal_point_shift_rel:.0%} of the image; it trades with the "
                        "rotation when matches do not cover the image: try "
                        "fit_principal_point=False)")
    if res.rmse_px > max_rmse_px:
        problems.append(f"RMSE {res.rmse_px:.1f} px > {max_rmse_px} px")
    if not converged and (final["shift_px"] > max_final_shift_px
                          or final["rotation_change_deg"] > max_final_rotation_deg
                          or final["centre_change_m"] > max_final_centre_m):
        problems.append(f"not converged after {len(history)} iterations: the last one still "
                        f"moved the image by {final['shift_px']:.2f} px, rotated the camera by "
                        f"{final['rotation_change_deg']:.3f} deg and moved it by "
                        f"{final['centre_change_m']:.2f} m (increase iterations, or give a "
                        "better approximate camera)")
    elif not converged:
        log.warning("registration: not fully converged after %d iterations (last change "
                    "%.4f deg, %.3f m)", len(history), final["rotation_change_deg"],
                    final["centre_change_m"])
    if res.n_inliers < min_inliers:
        problems.append(f"{res.n_inliers} inliers < {min_inliers}")
    if problems:
        fail("; ".join(problems) + f" ({final['matches']} matches, {res.n_inliers} inliers)",
             rendering, matches, use)

    # rendering from the final camera, for back-projection and the diagnostics
    rendering = render(cloud, cam, **ropts)
    if diag is not None:
        diag.mkdir(parents=True, exist_ok=True)
        sel = np.flatnonzero(use)[res.inliers]
        inl = np.zeros(len(matches), bool)
        inl[sel] = True
        try:
            _plot_matches(diag / "registration_matches.png", image, matched_rendering.image,
                          matches, inl, title=f"{int(inl.sum())} inlier matches, RMSE "
                                                f"{res.rmse_px:.2f} px")
            _plot_residuals(diag / "registration_residuals.png", image, px_real[sel],
                            res.residuals_px[res.inliers], res.rmse_px)
        except Exception as exc:
            log.warning("could not write registration diagnostics: %s", exc)
    return RegistrationResult(cam, res.rmse_px, res.n_inliers, final["matches"], history,
                              dist_fitted, rendering, converged)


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
            raise InputError(f"exclude_polygons: expected polygons (E, N in the project CRS), "
                             f"got a {g.geom_type}", key="exclude_polygons")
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
    canvas[:synth.shape[0], w:] = synth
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


def _plot_residuals(path, real, px, residuals, rmse):
    """Residual vectors (projected - observed, x50) on the real image."""
    fig = _figure(12, 12 * real.shape[0] / real.shape[1] + 0.5)
    ax = fig.add_axes([0, 0, 1, 0.95])
    ax.imshow(real)
    ax.set_axis_off()
    if len(px):
        ax.quiver(px[:, 0], px[:, 1], residuals[:, 0], -residuals[:, 1], color="yellow",
                  angles="xy", scale_units="xy", scale=1 / 50.0, width=0.0015)
    fig.suptitle(f"reprojection residuals x50 (RMSE {rmse:.2f} px, {len(px)} points)",
                 fontsize=10)
    _save(fig, path)


def _save(fig, path):
    """Write a figure atomically (a killed run never leaves half a PNG)."""
    from .io_utils import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
