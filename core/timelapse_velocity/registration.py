"""Image-to-geometry registration: the render-match-resect loop of one reference frame.

:func:`register_camera` follows Hendrickx et al.: render the coloured point cloud from the
current camera, match the real image against the rendering, reject outliers with a
fundamental-matrix RANSAC between the two images, give each synthetic keypoint the 3D point
of the nearest valid rendered pixel (within ``max_assign_px``), resect
(:func:`.resection.resect`), and iterate from the new pose. Each iteration's camera is judged
by :mod:`.registration_quality`; the loop raises :class:`RegistrationError` (after writing a
diagnostic figure, :mod:`.registration_figures`) rather than return a doubtful camera.
"""

from __future__ import annotations

import contextlib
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
from .camera_fit import coverage_ok, heldout_errors, parameter_sigmas, reprojection_errors
from .errors import InputError, RegistrationError
from .execution import in_background
from .intrinsics_choice import ChoiceSettings, choose_intrinsics, model_name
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
from .near_ground import NearGround, near_ground_matches
from .registration_figures import plot_matches, plot_residuals
from .registration_options import RegistrationOptions
from .registration_quality import (
    best_iteration,
    camera_warnings,
    cell_percentile,
    cloud_sample,
    error_stats,
    image_change_px,
    is_converged,
    match_coverage,
    match_depth,
    matched_depth_sample,
    refusal_problems,
)
from .render import render
from .resection import ResectionResult, resect

log = logging.getLogger(__name__)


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
    # the range's spread in the 5x5 window (inside the image; NaN: no geometry)
    rng32 = np.asarray(rendering.range_m, np.float32)
    five = np.ones((5, 5), np.uint8)
    lo = cv2.erode(
        np.where(np.isfinite(rng32), rng32, np.inf), five, borderType=cv2.BORDER_REPLICATE
    )
    hi = cv2.dilate(
        np.where(np.isfinite(rng32), rng32, -np.inf), five, borderType=cv2.BORDER_REPLICATE
    )
    ok = ~bad
    spread = hi[ny[ok], nx[ok]].astype(float) - lo[ny[ok], nx[ok]].astype(float)
    bad[ok] = spread > max_range_rel * rng32[ny[ok], nx[ok]].astype(float)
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


# ==== the registration loop ==================================================================
#: coarse to fine (learned matchers): once the previous iteration changed the image by less
#: than these (median, p95 px), the real keypoints are matched by NCC within this radius (px)
#: around the same position in the rendering instead of by the network
GUIDED_MEDIAN_PX = 1.0
GUIDED_P95_PX = 4.0
GUIDED_RADIUS_PX = 6
#: a fitted principal point farther than this share of the image size from the approximate
#: camera's is held there instead (it trades with the rotation when matches are a narrow band)
PRINCIPAL_POINT_MAX_SHIFT_REL = 0.02
#: an iteration with fewer usable pairs than ``min_inliers`` but at least this many (before
#: any camera was fitted) gives a coarse pose for the next rendering instead of failing
COARSE_MIN_PAIRS = 12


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


def image_features(image, options: RegistrationOptions | None = None, *, mask=None):
    """The features of the real ``image`` (H, W, 3) uint8 that :func:`register_camera`
    matches (``options.matcher``, at most ``options.max_keypoints``; ``mask`` (H, W) bool as
    there) -> :class:`~.matching.Features`. Computed once per registration; a caller may
    compute them beforehand (e.g. while the point cloud is read) and pass them in."""
    o = RegistrationOptions() if options is None else options
    return extract_features(image, o.matcher, mask=mask, max_keypoints=o.max_keypoints)


def register_camera(
    image,
    cloud,
    approx: Camera,
    options: RegistrationOptions | None = None,
    *,
    mask=None,
    features=None,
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
    assigns 3D points and calls :func:`.resection.resect` (pose, focal length, principal point,
    distortion per ``distortion``: "auto" | "none" | "k1k2" | "full", see there).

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

    Near ground: when the loop first converges with more than
    ``registration_quality.NEAR_GROUND_WARN_SHARE`` of the visible cloud nearer than
    ``NEAR_GROUND_FACTOR`` x its inliers' 2nd-percentile range (a foreground the cloud is
    too sparse to texture at full resolution, where the camera is extrapolated), it goes on,
    and every later iteration adds matches of that ground on both images reduced
    ``near_ground_scale`` times (:func:`.near_ground.near_ground_matches`; 0 disables),
    twice as much after an iteration in which few of them became inliers
    (:meth:`.near_ground.NearGround.escalate`).

    Convergence: the image-space change of the visible cloud (a subsample of the rendered
    pixels, without ground nearer than ``registration_quality.NEAR_GROUND_FACTOR`` x the
    inliers' 2nd-percentile range, which the matches do not determine) between this
    iteration's camera and the previous one has median < ``converge_median_px`` (or half
    the held-out median, if larger) and 95th percentile <
    ``converge_p95_px`` (or half the held-out p95) (and the iteration was a fine one, with
    dense matching, unless disabled); the loop stops there, before ``iterations`` if it can,
    else up to ``max_extra_iterations`` more. Raw parameter changes are not tested: principal
    point, pitch and centre trade against each other in a narrow view.

    Quality (each iteration): spatially cross-validated (held-out) reprojection error of the
    correspondences (:func:`.camera_fit.heldout_errors`; refitted to the inliers of the
    other folds): median over every correspondence that passed the geometric check, inlier
    or not (a camera wrong over much of the image has a large median); 95th percentile over
    the inliers (how well the camera extrapolates to cells it was not fitted to; over all
    correspondences the p95 measures the mismatches, not the camera), match coverage
    (:func:`.registration_quality.match_coverage`), parameter sigmas
    (:func:`.camera_fit.parameter_sigmas`). The principal point is fitted only when the
    inliers cover the image (:func:`.resection.resect`), under a Gaussian prior at the
    approximate camera's (sigma 5 % of the image size; focal length: 10 %); else held
    there. A fitted principal point that moves more than ``PRINCIPAL_POINT_MAX_SHIFT_REL``
    (2 %) of the image size is held at the approximate camera's and the resection repeated.
    The iteration with the lowest held-out median + 95th percentile is kept.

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
    ``registration_quality.COVERAGE_WARN``, no convergence, a principal point moved by more than
    ``max_principal_point_shift_rel`` of the image size.

    features: the real image's features from :func:`image_features` with the same
    ``options`` and ``mask``, when computed beforehand (None: computed here).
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
    ctx = _Context.build(image, mask, approx, o, _union_polygons(exclude_polygons))
    ropts = dict(o.render_options or {})
    diag = Path(diag_dir) if diag_dir is not None else None
    cam = approx.copy()
    history: list[dict] = []
    candidates: list[dict[str, Any]] = []  # one per iteration that fitted a camera
    n_max = int(o.iterations) + max(0, int(o.max_extra_iterations))
    state = _LoopState(features0=features)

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
                plot_matches(path, image, rendering_.image, matches_, inl_, title=msg)
            except Exception as exc:  # diagnostics must not hide the real error
                log.warning("could not write %s: %s", path, exc)
                path = None
        where = f"; diagnostic image: {path}" if path else ""
        raise RegistrationError(f"registration failed: {msg}; {hint}{where}")

    converged = False
    failure: tuple | None = None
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
        if state.features0 is None:  # the real image's features: computed once
            state.features0 = image_features(image, o, mask=mask)
        fine_stage = bool(history) and history[-1].get("rmse_px", math.inf) < 1.5
        matches, pairs, info = _iteration_pairs(ctx, it, cam, rendering, history, fine_stage, state)
        use = pairs.use
        px_real = matches.xy0 - pairs.offset  # where the real image sees the assigned 3D point
        res, failed, pp_held = _resect_iteration(ctx, it, cam, matches, pairs, px_real)
        if res is None:
            first = not candidates and not any(h.get("coarse") for h in history)
            coarse = _coarse_pose(cam, px_real[use], pairs.xyz[use], o) if first else None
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
        candidate = _judge_iteration(
            ctx, cam, res, pairs, px_real, rendering, fine_stage, pp_held, info
        )
        candidate.update(matches=matches, use=use, px_real=px_real, rendering=rendering)
        new, res = candidate["cam"], candidate["res"]
        converged = info["converged"]
        if _near_ground_goes_on(state.near, o, it + 1 == n_max, candidate, rendering, info):
            converged = False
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
            info["heldout_median_px"],
            candidate["n_checked"],
            info["heldout_p95_px"],
            info["image_change_median_px"],
            info["image_change_p95_px"],
        )
        if progress is not None:
            progress(it + 1, n_max, info)
        candidates.append(candidate)
        cam = new
        if converged:
            break

    best = best_iteration(candidates)
    if best is None:
        assert failure is not None  # the loop ran at least once
        msg, rend_, m_, u_ = failure
        fail(msg, rend_, m_, u_)
    cam, res, info = best["cam"], best["res"], best["info"]
    problems = refusal_problems(cam, approx, res, info, o)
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
    depth = match_depth(cam, best["x_in"], cloud_sample(best["rendering"], seed=o.seed))
    warnings_ = (
        [f"registration stopped early ({failure[0]}); kept iteration {info['k']}"]
        if failure is not None
        else []
    )
    warnings_ += camera_warnings(cam, approx, info, depth, None if converged else history, o)
    for w in warnings_:
        log.warning("registration: %s", w)

    # the rendering from the kept camera, for back-projection; the diagnostic figures of
    # the kept iteration are drawn meanwhile (the rendering's loops release the GIL)
    drawing = (
        in_background(_write_diagnostics, diag, image, best, name="diagnostics")
        if diag is not None
        else contextlib.nullcontext()
    )
    with drawing:
        rendering = render(cloud, cam, **ropts)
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


@dataclass(frozen=True)
class _Context:
    """What every iteration of one registration shares: the real ``image`` (H, W, 3) and its
    ``mask`` (H, W) bool or None, the approximate camera, the options, the ``excluded``
    geometry (moving zones, project CRS; or None), the intrinsics ``priors`` ((f, cx, cy),
    their weights) and the settings of the intrinsics choice."""

    image: np.ndarray
    mask: np.ndarray | None
    approx: Camera
    o: RegistrationOptions
    excluded: Any
    priors: tuple
    choice_settings: ChoiceSettings

    @classmethod
    def build(cls, image, mask, approx: Camera, o: RegistrationOptions, excluded) -> _Context:
        W, H = approx.width, approx.height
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
        return cls(image, mask, approx, o, excluded, priors, choice_settings)


@dataclass
class _Fallback:
    """The fallback matcher over the iterations: ``method`` (None until first needed, then
    the matcher, or "" for none), the real image's ``features0`` for it, and ``since``: the
    first iteration whose matches it completed (0: none yet; every later iteration gets its
    matches too)."""

    method: str | None = None
    features0: Any = None
    since: int = 0


def _near_ground_goes_on(
    near: NearGround, o: RegistrationOptions, last: bool, candidate: dict, rendering, info
) -> bool:
    """Whether the near ground keeps the loop going after this iteration (``candidate``, from
    ``rendering``; ``last``: no iteration may follow): the first converged camera that leaves
    much of the visible ground nearer than its inliers (the near-ground warning) starts the
    near-ground matches; an iteration whose near matches were mostly outliers widens their
    search (:meth:`.near_ground.NearGround.escalate`). Writes ``near_ground_inliers`` and
    ``near_ground_pending`` into ``info``."""
    if not o.near_ground_scale:
        return False
    if near.range_m is None:
        if not info["converged"] or last:
            return False
        if not near.decide(
            candidate["cam"], rendering, candidate["x_in"], o.near_ground_scale, o.seed
        ):
            return False
        why = (
            f"converged, but much of the visible ground is nearer than {near.range_m:.0f} m "
            "(half the inliers' nearest)"
        )
    elif near.matches is not None:
        a, b = near.matches
        sel = np.flatnonzero(candidate["use"])[candidate["res"].inliers]  # into the matches
        info["near_ground_inliers"] = n_in = int(((sel >= a) & (sel < b)).sum())
        if last or not near.escalate(n_in):
            return False
        why = f"{n_in} of {b - a} near-ground matches are inliers"
    else:
        return False
    info["near_ground_pending"] = True
    log.info(
        "registration iteration %d: %s: matching it on the images reduced %dx",
        info["k"],
        why,
        near.scale,
    )
    return True


@dataclass
class _LoopState:
    """What one registration's iterations carry forward: the real image's ``features0``
    for the matcher (computed in the first iteration), the ``fallback`` matcher's state,
    and the ``near`` ground decision."""

    features0: Any = None
    fallback: _Fallback = field(default_factory=_Fallback)
    near: NearGround = field(default_factory=NearGround)


def _iteration_pairs(
    ctx: _Context, it: int, cam: Camera, rendering, history, fine_stage, state: _LoopState
) -> tuple[Matches, _Pairs, dict]:
    """Iteration ``it``'s (0-based) matches of the real image with ``rendering`` (from
    ``cam``) and their 2D-3D pairs, with the fallback matcher's added where the matcher left
    fewer than ``min_inliers`` usable pairs -> (matches, pairs, the iteration's history
    dict so far). Coarse to fine: guided NCC at the keypoints once the previous iteration
    changed the image by little (learned matchers), dense NCC once its RMSE was < 1.5 px
    (``fine_stage``), and near-ground matches at a reduced scale once a converged camera
    left much of the visible cloud nearer than its inliers (:mod:`.near_ground`)."""
    o, image, mask = ctx.o, ctx.image, ctx.mask
    features0, fallback = state.features0, state.fallback
    synth_mask = _erode(np.asarray(rendering.valid, bool), 2)
    prev = history[-1] if history else {}
    guided = (
        o.matcher != "sift"
        and prev.get("image_change_median_px", math.inf) < GUIDED_MEDIAN_PX
        and prev.get("image_change_p95_px", math.inf) < GUIDED_P95_PX
    )
    if guided:  # the rendering agrees with the image to a few px: local NCC at the keypoints
        matches = guided_matches_ncc(
            features0, rendering.image, mask1=synth_mask, radius=GUIDED_RADIUS_PX
        )
    else:
        matches = _match_rendering(image, features0, rendering.image, synth_mask, o.matcher, o)
    n_feature = len(matches)
    n_dense = 0
    if o.dense_step_px and fine_stage:
        dense = DenseMatchOptions(step=int(o.dense_step_px), min_ncc=o.dense_min_ncc)
        dm = dense_matches_ncc(image, rendering.image, mask0=mask, mask1=synth_mask, options=dense)
        n_dense = len(dm)
        matches = matches.plus(dm)
    n_near = 0
    state.near.matches = None
    if o.near_ground_scale and state.near.range_m:  # decided at convergence (the loop)
        # coarser than the full-resolution matches: at most as many, so that they cannot
        # set the held-out median alone
        nm = near_ground_matches(
            image,
            rendering,
            state.near.range_m,
            mask=mask,
            scale=state.near.scale,
            max_points=max(len(matches), 1),
        )
        n_near = len(nm)
        state.near.matches = (len(matches), len(matches) + n_near)
        matches = matches.plus(nm)
    pairs = _pairs(matches, rendering, cam, o, ctx.excluded)
    n_fallback = 0
    # too few usable pairs from the matcher (e.g. XFeat against a rendering whose light
    # differs from the photo's): the fallback matcher's on the same pair are added, in
    # this iteration and every later one (the matcher failed once here)
    need_fallback = bool(fallback.since) or int(pairs.use.sum()) < o.min_inliers
    if need_fallback and fallback.method is None:
        fallback.method = fallback_for(o.matcher, o.fallback_matcher) or ""  # "": none
        if not fallback.method:
            log.info("registration: no fallback matcher for %s", o.matcher)
    if need_fallback and fallback.method:
        if fallback.features0 is None:
            fallback.features0 = extract_features(
                image, fallback.method, mask=mask, max_keypoints=o.max_keypoints
            )
        extra = _match_rendering(
            image, fallback.features0, rendering.image, synth_mask, fallback.method, o
        )
        n_fallback = len(extra)
        log.info(
            "registration iteration %d: %d usable pairs from %s%s; %d more matches from "
            "the fallback matcher %s",
            it + 1,
            int(pairs.use.sum()),
            o.matcher,
            f" (< min_inliers={o.min_inliers})" if not fallback.since else "",
            n_fallback,
            fallback.method,
        )
        fallback.since = fallback.since or it + 1
        matches = matches.plus(extra)
        pairs = _pairs(matches, rendering, cam, o, ctx.excluded)
    info: dict[str, Any] = {
        "k": it + 1,
        "iteration": it + 1,
        "matches": len(matches),
        "feature_matches": n_feature,
        "guided": bool(guided),
        "dense_matches": n_dense,
        "near_ground_matches": n_near,
        "near_ground_scale": state.near.scale if n_near else 0,
        "fallback_matches": n_fallback,
        "geometric_inliers": int(pairs.geo.sum()),
        "assigned": int(pairs.use.sum()),
        "excluded_zone": pairs.n_excluded,
    }
    return matches, pairs, info


def _resect_iteration(
    ctx: _Context, it: int, cam: Camera, matches: Matches, pairs: _Pairs, px_real
) -> tuple[ResectionResult | None, str | None, bool]:
    """Resect iteration ``it``'s usable pairs (``px_real`` (M, 2) px <-> ``pairs.xyz``)
    from ``cam`` -> (result or None, why it fitted none, whether the principal point was
    held). A fitted principal point farther than ``PRINCIPAL_POINT_MAX_SHIFT_REL`` from the
    approximate camera's is held there and the resection repeated."""
    o, approx = ctx.o, ctx.approx
    use, xyz = pairs.use, pairs.xyz
    pp_held = not o.fit_principal_point
    if use.sum() < o.min_inliers:
        n_excluded = pairs.n_excluded
        return (
            None,
            f"iteration {it + 1}: {len(matches)} matches, {int(pairs.geo.sum())} pass the "
            f"geometric check, {int(use.sum()) + n_excluded} have 3D points"
            + (f", {n_excluded} of them in the moving zones (not used)" if n_excluded else "")
            + f"; {int(use.sum())} usable (< min_inliers={o.min_inliers})",
            pp_held,
        )
    fit = functools.partial(
        resect,
        px_real[use],
        xyz[use],
        ransac_px=o.ransac_px,
        distortion=o.distortion,
        min_inliers=o.min_inliers,
        fit_focal=o.fit_focal,
        prior=approx,
        seed=o.seed,
    )
    try:
        res = fit(cam, fit_principal_point=o.fit_principal_point)
        if not pp_held and np.max(
            np.abs(res.camera.K[:2, 2] - approx.K[:2, 2])
        ) > PRINCIPAL_POINT_MAX_SHIFT_REL * max(approx.width, approx.height):
            # the principal point ran off with the rotation (a narrow band of
            # matches): hold it at the approximate camera's
            pp_held = True
            start = cam.copy()
            start.K[:2, 2] = approx.K[:2, 2]
            res = fit(start, fit_principal_point=False)
    except RegistrationError as exc:
        return None, f"iteration {it + 1}: {exc}", pp_held
    return res, None, pp_held


def _judge_iteration(
    ctx: _Context,
    cam: Camera,
    res: ResectionResult,
    pairs: _Pairs,
    px_real,
    rendering,
    fine_stage: bool,
    pp_held: bool,
    info: dict,
) -> dict[str, Any]:
    """The camera of one iteration (``res``, resected from ``cam``'s rendering) after the
    intrinsics choice, with its quality written into ``info`` (held-out errors, image
    change, coverage, sigmas, convergence) -> the candidate dict of :func:`best_iteration`
    (``info``, ``cam``, ``res``, ``held``, ``p_in``, ``x_in``, ``n_checked``)."""
    o, approx = ctx.o, ctx.approx
    W, H = approx.width, approx.height
    use, xyz = pairs.use, pairs.xyz
    new = res.camera
    p_in, x_in = px_real[use][res.inliers], xyz[use][res.inliers]
    dist_mode = ("full" if o.distortion == "full" else "k1k2") if res.distortion_fitted else "none"
    # resect fits the principal point only where the inliers cover the image
    fit_pp = not pp_held and coverage_ok(p_in, np.ones(len(p_in), bool), W, H)
    held_back = not fit_pp or (o.distortion == "auto" and not res.distortion_fitted)
    if o.choose_intrinsics and o.distortion == "auto" and held_back and fine_stage:
        # the matches do not cover the image: do they determine the principal point
        # and k1, k2 anyway? the model with the lowest held-out error decides (in fine
        # iterations only: the first matches, against a rendering pixels off, are few
        # and may all lie in a far band that trades intrinsics for near-ground error)
        choice = choose_intrinsics(new, px_real[use], xyz[use], res.inliers, ctx.choice_settings)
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
        priors=ctx.priors,
        f_scale=max(0.5, o.ransac_px / 4),
    )
    held = held_all[res.inliers]
    h_med, h_p95_all = error_stats(held_all)
    h_p95 = error_stats(held)[1]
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
        cam, new, matched_depth_sample(cloud_sample(rendering, seed=o.seed), new, x_in)
    )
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
            "coverage": match_coverage(p_in, W, H),
            "sigmas": sig,
            "centre_change_m": float(np.linalg.norm(new.C - cam.C)),
            "rotation_change_deg": rotation_angle_deg(new.R, cam.R),
            "focal_change_rel": float(new.focal_px / cam.focal_px - 1.0),
            "shift_px": _shift_px(cam, new, x_in),
            "distortion_fitted": res.distortion_fitted,
        }
    )
    info["converged"] = is_converged(
        (ch_med, ch_p95), (h_med, h_p95), o, fine_stage or not o.dense_step_px
    )
    return {
        "info": info,
        "cam": new,
        "res": res,
        "held": held,
        "p_in": p_in,
        "x_in": x_in,
        "n_checked": int(np.isfinite(held_all).sum()),
    }


def _write_diagnostics(diag: Path, image, best: dict) -> None:
    """``registration_matches.png`` and ``registration_residuals.png`` of the kept
    iteration ``best`` (a candidate of :func:`best_iteration`) into ``diag``."""
    diag.mkdir(parents=True, exist_ok=True)
    res, matches, use = best["res"], best["matches"], best["use"]
    sel = np.flatnonzero(use)[res.inliers]
    inl = np.zeros(len(matches), bool)
    inl[sel] = True
    try:
        plot_matches(
            diag / "registration_matches.png",
            image,
            best["rendering"].image,
            matches,
            inl,
            title=f"{int(inl.sum())} inlier matches, RMSE {res.rmse_px:.2f} px",
        )
        plot_residuals(
            diag / "registration_residuals.png",
            image,
            best["px_real"][sel],
            res.residuals_px[res.inliers],
            res.rmse_px,
            heldout=best["held"],
        )
    except Exception as exc:
        log.warning("could not write registration diagnostics: %s", exc)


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
