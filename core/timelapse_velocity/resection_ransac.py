"""Initial camera from 2D-3D pairs with many outliers: P4Pf LO-RANSAC.

:func:`ransac_camera` finds the pose and focal length of a pinhole camera with square pixels,
no skew and a known principal point (the image centre, or an approximate camera's) from
pixel <-> world correspondences of which most may be wrong (>= 80 % outliers: sky,
foreground and far-valley pixels given the coordinates of the nearest 3D point).

Minimal model: 4 pairs. For each sample a grid of focal lengths is tried; at each, the
3-point pose problem (Grunert's quartic) is solved from the first three pairs and the fourth
picks the focal length and the pose branch (a parabola through the three best grid values
refines f). 4-point samples need far fewer draws than the 6-point DLT (at 20 % inliers
~4 300 instead of ~110 000 for 99.9 % confidence) and do not degenerate on near-planar
terrain. Hypotheses are scored by a truncated quadratic (MSAC) with cheirality (points
behind the camera count as outliers); each new best is locally optimised (Levenberg-
Marquardt on its inliers, re-scored, repeated while it improves: LO-RANSAC).

Stopping rule: after each batch, ``k = log(1 - confidence) / log(1 - eta * w**4)`` with
the inlier ratio ``w`` of the best model clamped to ``(1e-9, 1 - 1e-9)`` and ``eta`` the
share of all-inlier samples whose noisy minimal solution is good enough (0.5); the search stops once
``k`` draws are made, or at the draw cap (enough for ``min_inlier_ratio`` at the same
confidence, at most ``max_draws``), or when ``time_budget_s`` is spent. One
``numpy.random.default_rng(seed)`` draws every sample, so the result depends only on the
input and the seed, unless the time budget stops the search (logged as a warning).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

from .camera import Camera

log = logging.getLogger(__name__)

SAMPLE_SIZE = 4


@dataclass
class RansacOptions:
    """confidence: probability that an all-inlier sample was drawn when the search stops.
    min_inlier_ratio: lowest inlier ratio the draw cap is sized for (0.1: ~140 000 draws;
    fewer when N is small: ~C(N, 4) (ln C(N, 4) + 3) draws see every 4-subset).
    max_draws: hard cap on samples. time_budget_s: wall-clock cap (s); None: none.
    batch: samples solved together (vectorised). focal_range_rel: (lo, hi) focal lengths
    searched without an approximate camera, as multiples of max(width, height).
    focal_prior_rel: +- relative range searched around an approximate camera's focal length.
    n_focal: focal-length grid values (log-spaced). lo_iterations: rounds of local
    optimisation per new best. min_sample_spread_rel: samples whose pixels lie closer than
    this share of max(width, height) (at least 8 px) to each other (or to the line through
    two of them) are rejected as degenerate. good_sample_share: share of all-inlier samples
    whose (noisy) minimal solution is close enough to gather the inliers (measured ~0.5-0.8
    at 0.3-0.5 px noise); the stopping rule counts only those."""

    confidence: float = 0.999
    min_inlier_ratio: float = 0.1
    max_draws: int = 1_000_000
    time_budget_s: float | None = 60.0
    batch: int = 128
    focal_range_rel: tuple[float, float] = (0.2, 5.0)
    focal_prior_rel: float = 0.3
    n_focal: int = 24
    lo_iterations: int = 4
    min_sample_spread_rel: float = 0.02
    good_sample_share: float = 0.5


@dataclass
class RansacResult:
    """camera: Camera (world coordinates, no distortion). inliers: (N,) bool at the threshold.
    draws: samples drawn. needed: draws the stopping rule asked for at the end.
    stopped_by: "confidence" | "draw cap" | "time budget". seconds: wall time."""

    camera: Camera
    inliers: np.ndarray
    draws: int
    needed: int
    stopped_by: str
    seconds: float

    @property
    def inlier_ratio(self) -> float:
        return float(np.mean(self.inliers)) if self.inliers.size else 0.0


def draws_needed(
    inlier_ratio: float, confidence: float, sample_size: int = SAMPLE_SIZE, eta: float = 1.0
) -> int:
    """Samples needed to draw, with probability ``confidence``, one all-inlier sample that
    is good (probability ``eta`` per all-inlier sample): ``log(1 - conf) / log(1 - eta w^s)``.

    ``inlier_ratio`` w is clamped to (1e-9, 1 - 1e-9), so neither 0 nor 1 divides by zero;
    returns at least 1 and at most 2**62."""
    w = min(max(float(inlier_ratio), 1e-9), 1.0 - 1e-9)
    conf = min(max(float(confidence), 1e-9), 1.0 - 1e-12)
    p_good = eta * w**sample_size
    denom = math.log1p(-p_good) if p_good < 1.0 else -math.inf
    if denom == 0.0:  # p_good below float resolution
        return 2**62
    return int(min(2**62, max(1, math.ceil(math.log(1.0 - conf) / denom))))


# ==== minimal solvers =========================================================================
def _p3p(bearings, world):
    """Grunert's 3-point pose, vectorised.

    bearings: (B, 3, 3) unit rays in the camera frame (x right, y down, z forward).
    world: (B, 3, 3) the three world points (m, local frame). Returns R (B, 4, 3, 3)
    world->camera, t (B, 4, 3) with ``x_cam = R @ X + t``, valid (B, 4) bool (real roots with
    positive distances); invalid branches hold NaN."""
    j1, j2, j3 = bearings[:, 0], bearings[:, 1], bearings[:, 2]
    X1, X2, X3 = world[:, 0], world[:, 1], world[:, 2]
    a2 = np.sum((X2 - X3) ** 2, axis=1)
    b2 = np.sum((X1 - X3) ** 2, axis=1)
    c2 = np.sum((X1 - X2) ** 2, axis=1)
    ca = np.sum(j2 * j3, axis=1)
    cb = np.sum(j1 * j3, axis=1)
    cg = np.sum(j1 * j2, axis=1)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        amc = (a2 - c2) / b2
        apc = (a2 + c2) / b2
        bmc = (b2 - c2) / b2
        bma = (b2 - a2) / b2
        A4 = (amc - 1) ** 2 - 4 * c2 / b2 * ca**2
        A3 = 4 * (amc * (1 - amc) * cb - (1 - apc) * ca * cg + 2 * c2 / b2 * ca**2 * cb)
        A2 = 2 * (
            amc**2
            - 1
            + 2 * amc**2 * cb**2
            + 2 * bmc * ca**2
            - 4 * apc * ca * cb * cg
            + 2 * bma * cg**2
        )
        A1 = 4 * (-amc * (1 + amc) * cb + 2 * a2 / b2 * cg**2 * cb - (1 - apc) * ca * cg)
        A0 = (1 + amc) ** 2 - 4 * a2 / b2 * cg**2
        ok = np.isfinite(A4) & (np.abs(A4) > 1e-12 * (np.abs(A0) + np.abs(A2) + 1e-300))
        A4s = np.where(ok, A4, 1.0)
        roots = _quartic_roots(A3 / A4s, A2 / A4s, A1 / A4s, A0 / A4s)  # (B, 4) complex
        v = roots.real
        real = np.abs(roots.imag) <= 1e-6 * np.maximum(1.0, np.abs(v))
        u = ((-1 + amc)[:, None] * v**2 - 2 * (amc * cb)[:, None] * v + (1 + amc)[:, None]) / (
            2 * (cg[:, None] - v * ca[:, None])
        )
        s1sq = b2[:, None] / (1 + v**2 - 2 * v * cb[:, None])
        s1 = np.sqrt(np.where(s1sq > 0, s1sq, np.nan))
        s2, s3 = u * s1, v * s1
        valid = ok[:, None] & real & (v > 0) & (u > 0) & np.isfinite(s1)
        Pc = np.stack(
            [s1[..., None] * j1[:, None], s2[..., None] * j2[:, None], s3[..., None] * j3[:, None]],
            axis=2,
        )  # (B, 4, 3, 3)
    Pc = np.where(valid[..., None, None], Pc, 0.0)
    R, t = _absolute_orientation(Pc, np.broadcast_to(world[:, None], Pc.shape))
    R = np.where(valid[..., None, None], R, np.nan)
    t = np.where(valid[..., None], t, np.nan)
    return R, t, valid


def _quartic_roots(b, c, d, e):
    """The 4 complex roots of ``x^4 + b x^3 + c x^2 + d x + e`` (Ferrari), vectorised.

    b, c, d, e: (B,) real. Returns (B, 4) complex, polished by two Newton steps; NaN where
    the coefficients are not finite."""
    with np.errstate(all="ignore"):
        p = c - 3 * b * b / 8  # depressed quartic y^4 + p y^2 + q y + r, x = y - b/4
        q = d - b * c / 2 + b**3 / 8
        r = e - b * d / 4 + b * b * c / 16 - 3 * b**4 / 256
        # resolvent cubic m^3 + p m^2 + (p^2/4 - r) m - q^2/8 = 0 (Cardano; largest |m|)
        a2, a1, a0 = p, p * p / 4 - r, -q * q / 8
        P = a1 - a2 * a2 / 3
        Q = 2 * a2**3 / 27 - a2 * a1 / 3 + a0
        sq = np.sqrt(((Q / 2) ** 2 + (P / 3) ** 3).astype(complex))
        u1, u2 = -Q / 2 + sq, -Q / 2 - sq
        u = np.where(np.abs(u1) >= np.abs(u2), u1, u2) ** (1 / 3)
        ms = []
        for k in range(3):
            uk = u * np.exp(2j * np.pi * k / 3)
            ms.append(uk + np.where(np.abs(uk) > 0, -P / (3 * uk), 0) - a2 / 3)
        ms = np.stack(ms, axis=-1)
        m = ms[np.arange(len(b)), np.argmax(np.nan_to_num(np.abs(ms), nan=-1.0), axis=1)]
        s2m = np.sqrt(2 * m)
        roots = []
        for sgn in (1.0, -1.0):  # y^2 - sgn s2m y + (p/2 + m + sgn q / (2 s2m)) = 0
            B_ = -sgn * s2m
            D_ = np.sqrt(B_ * B_ - 4 * (p / 2 + m + sgn * q / (2 * s2m)))
            roots += [(-B_ + D_) / 2, (-B_ - D_) / 2]
        x = np.stack(roots, axis=-1) - (b / 4)[:, None]
        b_, c_, d_, e_ = (v[:, None] for v in (b, c, d, e))
        for _ in range(2):
            fx = (((x + b_) * x + c_) * x + d_) * x + e_
            dfx = ((4 * x + 3 * b_) * x + 2 * c_) * x + d_
            x = np.where(np.abs(dfx) > 0, x - fx / dfx, x)
    return x


def _absolute_orientation(cam_pts, world_pts):
    """Rotation and translation with ``cam = R @ world + t`` from two congruent triangles.

    cam_pts, world_pts: (..., 3, 3) (three points, xyz). Each triangle gives an orthonormal
    frame (first edge, normal, their cross product); R maps one frame onto the other
    (exact for the congruent triangles P3P returns). Returns R (..., 3, 3), t (..., 3)."""

    def frame(P):
        e1 = P[..., 1, :] - P[..., 0, :]
        e1 = e1 / np.linalg.norm(e1, axis=-1, keepdims=True)
        e3 = np.cross(e1, P[..., 2, :] - P[..., 0, :])
        e3 = e3 / np.linalg.norm(e3, axis=-1, keepdims=True)
        return np.stack([e1, np.cross(e3, e1), e3], axis=-1)  # columns

    with np.errstate(invalid="ignore", divide="ignore"):
        R = frame(cam_pts) @ np.swapaxes(frame(world_pts), -1, -2)
    t = cam_pts.mean(axis=-2) - (R @ world_pts.mean(axis=-2)[..., None])[..., 0]
    return R, t


def _project(R, t, f, uv_c, X):
    """Squared reprojection errors (px^2) of hypotheses; behind the camera: inf.

    R (H, 3, 3), t (H, 3), f (H,), uv_c (N, 2) centred pixels, X (N, 3) local world points.
    Returns (H, N)."""
    pc = X[None] @ np.swapaxes(R, 1, 2) + t[:, None, :]
    z = pc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        u = f[:, None] * pc[..., 0] / z - uv_c[None, :, 0]
        v = f[:, None] * pc[..., 1] / z - uv_c[None, :, 1]
        e2 = u * u + v * v
    return np.where((z > 0) & np.isfinite(e2), e2, np.inf)


def _p4pf(uv_c, X, focals):
    """Pose and focal length from 4 pairs per sample.

    uv_c: (B, 4, 2) pixels minus the principal point. X: (B, 4, 3) local world points (m).
    focals: (F,) increasing grid (px). Returns R (B, 3, 3), t (B, 3), f (B,), ok (B,)."""
    B, F = uv_c.shape[0], len(focals)

    def solve(fvals):  # fvals (B, G) -> R (B, G, 4, 3, 3), t, err4 (B, G, 4) px^2
        G = fvals.shape[1]
        rays = np.concatenate(
            [uv_c[:, None, :3, :] / fvals[:, :, None, None], np.ones((B, G, 3, 1))], axis=3
        )
        rays /= np.linalg.norm(rays, axis=3, keepdims=True)
        Xw = np.broadcast_to(X[:, None, :3], (B, G, 3, 3)).reshape(B * G, 3, 3)
        R, t, valid = _p3p(rays.reshape(B * G, 3, 3), Xw)
        R = R.reshape(B, G, 4, 3, 3)
        t = t.reshape(B, G, 4, 3)
        p4 = (R @ X[:, None, None, 3, :, None])[..., 0] + t
        with np.errstate(divide="ignore", invalid="ignore"):
            du = fvals[..., None] * p4[..., 0] / p4[..., 2] - uv_c[:, None, None, 3, 0]
            dv = fvals[..., None] * p4[..., 1] / p4[..., 2] - uv_c[:, None, None, 3, 1]
            e = du * du + dv * dv
        e = np.where(valid.reshape(B, G, 4) & (p4[..., 2] > 0) & np.isfinite(e), e, np.inf)
        return R, t, e

    fgrid = np.broadcast_to(focals, (B, F))
    _, _, e = solve(fgrid)
    e_best = e.min(axis=2)  # (B, F)
    i = np.argmin(e_best, axis=1)
    ok = np.isfinite(e_best[np.arange(B), i])
    lf = np.log(focals)
    h = lf[1] - lf[0] if F > 1 else 0.0
    lf_star = lf[i]
    if F >= 3:  # parabola through the neighbours (|r|^2 is quadratic where r is linear in f)
        i0 = np.clip(i, 1, F - 2)
        y0, y1, y2 = (e_best[np.arange(B), i0 + d] for d in (-1, 0, 1))
        with np.errstate(invalid="ignore", divide="ignore"):
            den = y0 - 2 * y1 + y2
            step = 0.5 * (y0 - y2) / den
        good = np.isfinite(step) & (den > 0) & (np.abs(step) <= 1.0)
        lf_star = np.where(good, lf[i0] + step * h, lf_star)
    # two more parabolas on finer stencils around the estimate
    for h2 in (h / 4, h / 16) if h > 0 else ():
        _, _, e3 = solve(np.exp(lf_star[:, None] + np.array([-h2, 0.0, h2])))
        y0, y1, y2 = e3.min(axis=2).T
        with np.errstate(invalid="ignore", divide="ignore"):
            den = y0 - 2 * y1 + y2
            step = 0.5 * (y0 - y2) / den
        good = np.isfinite(step) & (den > 0) & (np.abs(step) <= 2.0)
        lf_star = np.where(good, lf_star + step * h2, lf_star)
    f_star = np.exp(lf_star)
    R, t, e = solve(f_star[:, None])
    k = np.argmin(e[:, 0], axis=1)
    Rb = R[np.arange(B), 0, k]
    tb = t[np.arange(B), 0, k]
    ok &= np.isfinite(e[np.arange(B), 0, k])
    return Rb, tb, f_star, ok


def _degenerate(uv, X, min_spread_px):
    """(B,) True for samples with pixels closer than ``min_spread_px`` to each other or to
    the line through two others, or with (near-)collinear / repeated world points."""
    B, k = uv.shape[:2]
    bad = np.zeros(B, bool)
    for a in range(k):
        for b in range(a + 1, k):
            bad |= np.linalg.norm(uv[:, a] - uv[:, b], axis=1) < min_spread_px
            dX = np.linalg.norm(X[:, a] - X[:, b], axis=1)
            bad |= dX < 1e-6 * (1.0 + np.linalg.norm(X[:, a], axis=1))
    # the first three (the P3P triple): not collinear in the image nor in the world
    d1, d2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    area = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    bad |= area < min_spread_px * np.maximum(np.linalg.norm(d1, axis=1), np.linalg.norm(d2, axis=1))
    w1, w2 = X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]
    cross = np.linalg.norm(np.cross(w1, w2), axis=1)
    bad |= cross < 1e-3 * np.linalg.norm(w1, axis=1) * np.linalg.norm(w2, axis=1)
    return bad


# ==== local optimisation =======================================================================
def _local_optimise(R, t, f, uv_c, X, thr, rounds, fit_focal):
    """LM (soft-L1) of rotation, translation and focal length on the inliers at ``thr``,
    re-selected after each round while the MSAC cost drops. Returns (R, t, f, cost)."""
    from scipy.optimize import least_squares

    def cost_of(R_, t_, f_):
        e2 = _project(R_[None], t_[None], np.array([f_]), uv_c, X)[0]
        return float(np.sum(np.minimum(e2, thr * thr))), e2

    best_cost, e2 = cost_of(R, t, f)
    for _ in range(rounds):
        inl = e2 < thr * thr
        if inl.sum() < 6:
            break
        p, Xi = uv_c[inl], X[inl]
        x0 = np.concatenate([cv2.Rodrigues(R)[0].ravel(), t, [math.log(f)] if fit_focal else []])

        def fun(x, p=p, Xi=Xi, f=f):
            Rx = cv2.Rodrigues(x[:3])[0]
            fx = math.exp(x[6]) if fit_focal else f
            pc = Xi @ Rx.T + x[3:6]
            z = np.where(pc[:, 2] > 1e-9, pc[:, 2], 1e-9)
            return np.concatenate([fx * pc[:, 0] / z - p[:, 0], fx * pc[:, 1] / z - p[:, 1]])

        try:
            sol = least_squares(
                fun, x0, loss="soft_l1", f_scale=max(0.5, thr / 3), method="trf", max_nfev=30
            )
        except (ValueError, np.linalg.LinAlgError):
            break
        R1 = cv2.Rodrigues(sol.x[:3])[0]
        t1 = sol.x[3:6]
        f1 = math.exp(sol.x[6]) if fit_focal else f
        c1, e2_1 = cost_of(R1, t1, f1)
        if not c1 < best_cost:
            break
        R, t, f, best_cost, e2 = R1, t1, f1, c1, e2_1
    return R, t, f, best_cost


# ==== the search ================================================================================
def ransac_camera(
    px,
    xyz_local,
    width: int,
    height: int,
    thr_px: float,
    *,
    origin=(0.0, 0.0, 0.0),
    principal_point=None,
    approx: Camera | None = None,
    fit_focal: bool = True,
    seed: int = 0,
    options: RansacOptions | None = None,
) -> RansacResult | None:
    """Robust pose + focal length from 2D-3D pairs (see the module docstring).

    px: (N, 2) pixels. xyz_local: (N, 3) world points minus ``origin`` (m). width, height:
    image size (px). thr_px: inlier threshold (px) of the search. principal_point: (cx, cy)
    px, default ``approx``'s or the image centre ((W-1)/2, (H-1)/2). approx: approximate
    camera used as a prior: its focal length (+- ``focal_prior_rel``) bounds the focal
    search and its principal point is used. fit_focal=False: the focal length is
    ``approx.focal_px`` (needs ``approx``). Returns None when no sample gives a model with
    >= 6 inliers (too few pairs, all samples degenerate)."""
    opt = options or RansacOptions()
    t_start = time.perf_counter()
    px = np.asarray(px, float).reshape(-1, 2)
    X = np.asarray(xyz_local, float).reshape(-1, 3)
    n = len(px)
    if n < SAMPLE_SIZE + 2:
        return None
    if principal_point is None:
        principal_point = (
            (approx.K[0, 2], approx.K[1, 2])
            if approx is not None
            else ((width - 1) / 2.0, (height - 1) / 2.0)
        )
    cx, cy = map(float, principal_point)
    uv_c = px - [cx, cy]
    if not fit_focal:
        if approx is None:
            raise ValueError("ransac_camera: fit_focal=False needs an approximate camera")
        focals = np.array([approx.focal_px])
    elif approx is not None:
        r = 1.0 + opt.focal_prior_rel
        focals = approx.focal_px * np.geomspace(1.0 / r, r, max(3, opt.n_focal // 4))
    else:
        s = max(width, height)
        focals = s * np.geomspace(opt.focal_range_rel[0], opt.focal_range_rel[1], opt.n_focal)
    thr2 = thr_px * thr_px
    rng = np.random.default_rng(seed)
    # large sets: pre-score every hypothesis on a fixed subset, fully score the best few
    sub = np.sort(rng.choice(n, 400, replace=False)) if n > 1200 else None
    spread = max(8.0, opt.min_sample_spread_rel * max(width, height))
    eta = min(max(opt.good_sample_share, 1e-3), 1.0)
    cap = min(int(opt.max_draws), draws_needed(opt.min_inlier_ratio, opt.confidence, eta=eta))
    n_subsets = math.comb(n, SAMPLE_SIZE)
    cap = max(1, min(cap, math.ceil(n_subsets * (math.log(n_subsets) + 3))))
    best = None  # (cost, R, t, f, n_inliers)
    draws, needed, stopped = 0, cap, "draw cap"
    while draws < min(needed, cap):
        m = int(min(opt.batch, max(1, min(needed, cap) - draws)))
        m = max(m, min(opt.batch, 16))
        idx = rng.integers(0, n, size=(m, SAMPLE_SIZE))
        draws += m
        srt = np.sort(idx, axis=1)
        bad = np.any(srt[:, 1:] == srt[:, :-1], axis=1)  # a pair drawn twice
        bad |= _degenerate(px[idx], X[idx], spread)
        if not np.all(bad):
            sel = idx[~bad]
            R, t, f, ok = _p4pf(uv_c[sel], X[sel], focals)
            R, t, f = R[ok], t[ok], f[ok]
            if len(f):
                if sub is not None:
                    e2s = _project(R, t, f, uv_c[sub], X[sub])
                    top = np.argsort(np.sum(np.minimum(e2s, thr2), axis=1))[:8]
                    R, t, f = R[top], t[top], f[top]
                e2 = _project(R, t, f, uv_c, X)
                cost = np.sum(np.minimum(e2, thr2), axis=1)
                j = int(np.argmin(cost))
                if best is None or cost[j] < best[0]:
                    Rj, tj, fj, cj = _local_optimise(
                        R[j], t[j], float(f[j]), uv_c, X, thr_px, opt.lo_iterations, fit_focal
                    )
                    if best is None or cj < best[0]:
                        e2j = _project(Rj[None], tj[None], np.array([fj]), uv_c, X)[0]
                        best = (cj, Rj, tj, fj, int(np.count_nonzero(e2j < thr2)))
                        needed = draws_needed(best[4] / n, opt.confidence, eta=eta)
        if draws >= needed:
            stopped = "confidence"
            break
        if opt.time_budget_s is not None and time.perf_counter() - t_start > opt.time_budget_s:
            stopped = "time budget"
            log.warning(
                "resection RANSAC stopped by its %.0f s time budget after %d draws "
                "(%d needed for %.1f %% confidence): the result may depend on the "
                "machine's speed",
                opt.time_budget_s,
                draws,
                needed,
                100 * opt.confidence,
            )
            break
    seconds = time.perf_counter() - t_start
    if best is None or best[4] < 6:
        return None
    _, R, t, f, _ = best
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    C = -R.T @ t + np.asarray(origin, float)
    cam = Camera(width, height, K, R, C)
    inl = _project(R[None], t[None], np.array([f]), uv_c, X)[0] < thr2
    log.debug(
        "resection RANSAC: %d draws (%d needed), %d/%d inliers, f=%.1f px, %.2f s",
        draws,
        needed,
        int(inl.sum()),
        n,
        f,
        seconds,
    )
    return RansacResult(cam, inl, draws, int(min(needed, 2**62)), stopped, seconds)
