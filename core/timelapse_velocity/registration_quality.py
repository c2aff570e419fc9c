"""Quality of a registered camera: what the loop judges and what camera.json reports.

Image-space change of the visible cloud between two cameras (convergence), match coverage
of the image, regional (per-cell) error percentiles, the matches' ranges against the
visible ground's (:func:`match_depth`), the convergence test and the choice of the
iteration to keep (:func:`best_iteration`), the refusal checks and the warnings of a kept
camera (:func:`refusal_problems`, :func:`camera_warnings`). Pixels are image px of the
reference frame; ranges in m from the camera centre (project CRS).
"""

from __future__ import annotations

import math

import numpy as np

from .camera import Camera
from .registration_options import RegistrationOptions

#: coverage grid (columns, rows) and the inliers a cell needs to count as covered
COVERAGE_GRID = (8, 6)
COVERAGE_MIN_PER_CELL = 3
#: a kept camera with less coverage than this gets a warning
COVERAGE_WARN = 0.25
#: visible ground nearer than this share of the matches' 2nd-percentile range is "nearer
#: than the matches"; a kept camera that sees more of it than NEAR_GROUND_WARN_SHARE of the
#: rendered image gets a warning (its error there is extrapolated and grows as 1 / range)
NEAR_GROUND_FACTOR = 0.5
NEAR_GROUND_WARN_SHARE = 0.1


def cloud_sample(rendering, n: int = 5000, seed: int = 0) -> np.ndarray:
    """(<= n, 3) world XYZ of a random subsample of the rendered (visible) pixels."""
    xyz = np.asarray(rendering.xyz, float).reshape(-1, 3)
    keep = np.asarray(rendering.valid, bool).ravel().copy()
    for c in range(3):  # per coordinate: no copy of the whole map
        keep &= np.isfinite(xyz[:, c])
    idx = np.flatnonzero(keep)
    if len(idx) > n:
        idx = idx[np.random.default_rng(seed).choice(len(idx), n, replace=False)]
    return xyz[idx]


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


def near_ground_range_m(cam: Camera, x_in) -> float:
    """Range (m) below which visible ground is "nearer than the matches":
    ``NEAR_GROUND_FACTOR`` x the 2nd-percentile range of the inliers ``x_in`` (N, 3) from
    ``cam``; 0 without inliers."""
    x_in = np.asarray(x_in, float).reshape(-1, 3)
    if not len(x_in):
        return 0.0
    return float(NEAR_GROUND_FACTOR * np.percentile(np.linalg.norm(x_in - cam.C, axis=1), 2))


def matched_depth_sample(visible_xyz, cam: Camera, x_in) -> np.ndarray:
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


def error_stats(e) -> tuple[float, float]:
    """(median, 95th percentile) of the finite values of ``e`` (N,) px; (inf, inf) if none."""
    e = np.asarray(e, float)
    e = e[np.isfinite(e)]
    if not len(e):
        return math.inf, math.inf
    return float(np.median(e)), float(np.percentile(e, 95))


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
        med, p95 = error_stats(e)
        c["info"]["final_matches_px"] = [med, p95]
        scores.append(med + p95)
    best, best_score = last, (1.0 - EARLIER_MARGIN) * scores[-1]
    for c, score in zip(candidates[:-1], scores[:-1]):
        if score < best_score:
            best, best_score = c, score
    return best


def refusal_problems(cam: Camera, approx: Camera, res, info: dict, o: RegistrationOptions) -> list:
    """Why the kept camera ``cam`` (its resection ``res``, its history dict ``info``) must
    be refused, as sentences (empty: keep it): focal length or centre moved beyond
    ``o.max_focal_change`` / ``o.max_centre_move_m`` from ``approx``, RMSE above
    ``o.max_rmse_px``, fewer than ``o.min_inliers`` inliers, held-out median above
    ``o.max_heldout_px``."""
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
    return problems


def camera_warnings(
    cam: Camera, approx: Camera, info: dict, depth: dict, history, o: RegistrationOptions
) -> list:
    """Warnings for a kept camera ``cam`` (its history dict ``info``; ``depth`` from
    :func:`match_depth`), as sentences for the run summary and the report: held-out median /
    p95 above ``o.warn_heldout_median_px`` / ``o.warn_heldout_p95_px``, coverage below
    ``COVERAGE_WARN``, more than ``NEAR_GROUND_WARN_SHARE`` of the visible ground nearer
    than the matches, not converged (``history``: the iterations' dicts, None when the loop
    converged), principal point moved by more than ``o.max_principal_point_shift_rel`` of
    the image size from ``approx``'s."""
    out = []
    if info["heldout_median_px"] > o.warn_heldout_median_px:
        out.append(
            f"held-out reprojection error median {info['heldout_median_px']:.2f} "
            f"px > {o.warn_heldout_median_px} px: the camera fits its matches "
            "loosely and may be off by pixels away from them; a better "
            "approximate camera, another matcher, ground control points or a "
            "mask of changed areas may help"
        )
    if info["heldout_p95_px"] > o.warn_heldout_p95_px:
        out.append(
            f"held-out reprojection error 95th percentile "
            f"{info['heldout_p95_px']:.1f} px > {o.warn_heldout_p95_px} px: the "
            "camera may be wrong away from its matches (see "
            "registration_residuals.png); a better approximate camera, ground "
            "control points or a mask of changed areas may help"
        )
    if info["coverage"] < COVERAGE_WARN:
        out.append(
            f"matches cover only {info['coverage']:.0%} of the image "
            f"({COVERAGE_GRID[0]}x{COVERAGE_GRID[1]} cells): the camera is "
            "extrapolated elsewhere"
        )
    if depth["nearer_ground_share"] > NEAR_GROUND_WARN_SHARE:
        near_m, match_m = depth["nearest_ground_m"], depth["match_range_m"][0]
        out.append(
            f"{depth['nearer_ground_share']:.0%} of the visible ground is nearer than "
            f"{NEAR_GROUND_FACTOR:g}x the nearest matches ({match_m:.0f} m; the ground comes "
            f"to {near_m:.0f} m): the camera is extrapolated there and its error grows as "
            f"1 / range (x{match_m / max(near_m, 1e-3):.0f} at {near_m:.0f} m; a centre "
            f"error of 0.1 m moves that ground by {cam.focal_px * 0.1 / max(near_m, 1e-3):.1f}"
            " px); a denser point cloud of the foreground, ground control points there or a "
            "mask of the foreground help"
        )
    if history is not None:
        last = history[-1]
        out.append(
            f"not converged after {len(history)} iterations (last image change "
            f"{last.get('image_change_median_px', math.nan):.2f} px median, "
            f"{last.get('image_change_p95_px', math.nan):.2f} px p95); kept iteration "
            f"{info['k']}"
        )
    pp_shift = float(np.max(np.abs(cam.K[:2, 2] - approx.K[:2, 2])))
    if pp_shift > o.max_principal_point_shift_rel * max(cam.width, cam.height):
        out.append(
            f"principal point moved {pp_shift:.0f} px from the approximate one "
            f"(> {o.max_principal_point_shift_rel:.0%} of the image)"
        )
    return out
