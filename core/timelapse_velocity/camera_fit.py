"""Fitting a pinhole camera to pixel <-> world correspondences: the parameter vector, robust
Levenberg-Marquardt refinement, reprojection errors, the coverage test that decides which
intrinsics the points determine, spatially cross-validated (held-out) errors and parameter
sigmas. Used by :mod:`.registration` (resection and the render-match-resect loop).

World points are in the project CRS (m); fits work in a local frame (world minus ``origin``,
m) so that float64 keeps sub-millimetre precision with LV95 coordinates. Pixels: (x, y) of
the image, origin at the top-left pixel's centre.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.optimize import least_squares

from .camera import Camera

#: spatial folds of the held-out error (a 4x4 grid of image cells in 4 interleaved folds)
HELDOUT_FOLDS = 4


# ==== camera parameter vector ==================================================================
class CameraModel:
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


def reprojection_errors(cam: Camera, px, xyz):
    proj, depth = cam.project(xyz)
    res = proj - px
    res[~(depth > 0)] = 1e6
    return res, np.linalg.norm(res, axis=1)


def count_inliers(cam, px, xyz, thr) -> int:
    return int(np.count_nonzero(reprojection_errors(cam, px, xyz)[1] < thr))


def coverage_ok(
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


def distortion_plausible(cam: Camera) -> bool:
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


def refine_camera(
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
    model = CameraModel(cam, origin, fit_focal, fit_pp, dist_mode)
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


#: a richer model (more free parameters) replaces a simpler one only when its held-out
#: score is lower by more than this share (camera intrinsics, the stable ground's motion)
MODEL_MARGIN = 0.1


def beats_simpler(score: float, simpler_score: float) -> bool:
    """A richer model's held-out ``score`` beats the simpler choice's by :data:`MODEL_MARGIN`."""
    return score < (1.0 - MODEL_MARGIN) * simpler_score


def spatial_folds(px, width, height, k=HELDOUT_FOLDS) -> np.ndarray:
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
    (:func:`spatial_folds`), the camera is refitted (from ``cam``, same free parameters) to
    the points of the other folds that are in ``fit_mask`` ((N,) bool, the inliers; default
    all) and evaluated on *every* point of the fold, inlier or not: what the camera predicts
    where it was not fitted. NaN where a fold could not be fitted (< 6 training points)."""
    px = np.asarray(px, float).reshape(-1, 2)
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    fit_mask = np.ones(len(px), bool) if fit_mask is None else np.asarray(fit_mask, bool)
    out = np.full(len(px), np.nan)
    if len(px) < 12:
        return out
    folds = spatial_folds(px, cam.width, cam.height, k)
    origin = cam.C.copy()
    X_ = xyz - origin
    for f in range(k):
        test = folds == f
        train = ~test & fit_mask
        if not test.any() or train.sum() < 6:
            continue
        fc = refine_camera(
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
        out[test] = reprojection_errors(fc, px[test], xyz[test])[1]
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
