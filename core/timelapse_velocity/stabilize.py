"""Per-frame homography to the reference frame (SIFT + RANSAC, moving area masked); the
residual motion left after it is corrected from stable-area tracks (``stable_motion.py``).

Pixels are (x, y) = (column, row), origin at the centre of the top-left pixel. A homography
``H`` (3, 3) maps pixels of a frame to pixels of the reference frame.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import cv2
import numpy as np
import pandas as pd

from .errors import InputError
from .tracking.queries import grid_queries
from .tracking.similarity import ncc, patches

H_COLUMNS = [f"h{r}{c}" for r in range(3) for c in range(3)]


def apply_homography(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Map (N, 2) px through H (3, 3) -> (N, 2) px; NaN rows stay NaN."""
    H = np.asarray(H, dtype=np.float64).reshape(3, 3)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    hom = xy @ H[:, :2].T + H[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        return hom[:, :2] / hom[:, 2:3]


def homography_from_row(row) -> np.ndarray:
    """(3, 3) homography from a row of ``estimate_homographies`` output."""
    return np.array([row[c] for c in H_COLUMNS], dtype=np.float64).reshape(3, 3)


def _features(gray: np.ndarray, mask: np.ndarray | None, n_features: int):
    sift = cv2.SIFT_create(nfeatures=n_features)
    m = None if mask is None else mask.astype(np.uint8) * 255
    kp, desc = sift.detectAndCompute(gray, m)
    pts = np.array([k.pt for k in kp], dtype=np.float64).reshape(-1, 2)
    return pts, desc


def _match(desc_a, desc_b, ratio: float):
    if desc_a is None or desc_b is None or len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros((0, 2), int)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    pairs = matcher.knnMatch(desc_a, desc_b, k=2)
    good = [
        (m.queryIdx, m.trainIdx)
        for m, *rest in pairs
        if rest and m.distance < ratio * rest[0].distance
    ]
    return np.array(good, int).reshape(-1, 2)


def _fit(src: np.ndarray, dst: np.ndarray, ransac_px: float):
    """RANSAC + least-squares homography src -> dst -> (H or None, n_inliers, rmse_px)."""
    if len(src) < 4:
        return None, 0, np.nan
    H, inl = cv2.findHomography(src, dst, cv2.RANSAC, ransac_px, maxIters=5000, confidence=0.999)
    if H is None:
        return None, 0, np.nan
    inl = inl.ravel().astype(bool)
    if inl.sum() >= 4:
        H_ls, _ = cv2.findHomography(src[inl], dst[inl], 0)  # least squares on the inliers
        if H_ls is not None:
            H = H_ls
    H = H / H[2, 2]
    # tighten: drop inliers far above the typical residual (slowly moving ground that
    # passed the RANSAC threshold), refit by least squares
    res = np.linalg.norm(apply_homography(H, src) - dst, axis=1)
    tight = inl & (res <= max(0.3, 3.0 * float(np.median(res[inl]))))
    if 8 <= tight.sum() < inl.sum():
        H_t, _ = cv2.findHomography(src[tight], dst[tight], 0)
        if H_t is not None:
            H, inl = H_t / H_t[2, 2], tight
    res = np.linalg.norm(apply_homography(H, src[inl]) - dst[inl], axis=1)
    rmse = float(np.sqrt(np.mean(res**2))) if len(res) else np.nan
    return H, int(inl.sum()), rmse


def _klt_pairs(img, ref, ref_grid, fb_max_px=0.5, ncc_min=0.7, guess=None, ref_patches=None):
    """Stable-area grid tracked reference -> frame by LK (forward-backward + NCC checked).

    ``guess`` (M, 2): predicted frame px of the grid (e.g. from a coarse homography); then
    a shallow pyramid suffices. ``ref_patches``: the grid's reference patches, reused.
    Returns (frame px (K, 2), reference px (K, 2)). Works for small camera motion (tens of
    px) and survives illumination changes that defeat descriptor matching.
    """
    p0 = ref_grid.astype(np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    if guess is None:
        kw = dict(winSize=(31, 31), maxLevel=4, criteria=crit)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(ref, img, p0, None, **kw)
    else:
        kw = dict(winSize=(21, 21), maxLevel=2, criteria=crit)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(
            ref,
            img,
            p0,
            guess.astype(np.float32).reshape(-1, 1, 2),
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
            **kw,
        )
    pb, st2, _ = cv2.calcOpticalFlowPyrLK(
        img, ref, p1, p0.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **kw
    )
    p1, pb = p1.reshape(-1, 2).astype(np.float64), pb.reshape(-1, 2).astype(np.float64)
    h, w = ref.shape
    ok = (
        (st1.ravel() == 1)
        & (st2.ravel() == 1)
        & (np.linalg.norm(pb - ref_grid, axis=1) <= fb_max_px)
    )
    ok &= (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
    idx = np.flatnonzero(ok)
    if len(idx):
        rp = patches(ref, ref_grid[idx], 10) if ref_patches is None else ref_patches[idx]
        c = ncc(rp, patches(img, p1[idx], 10))
        idx = idx[c >= ncc_min]
    return p1[idx], ref_grid[idx]


def _resize(gray: np.ndarray, scale: float) -> np.ndarray:
    if scale == 1.0:
        return gray
    h, w = gray.shape[:2]
    return cv2.resize(
        gray,
        (max(1, int(round(w * scale))), max(1, int(round(h * scale)))),
        interpolation=cv2.INTER_AREA,
    )


@dataclass(frozen=True)
class StabilizeOptions:
    """How :func:`estimate_homographies` stabilises (its docstring tells the steps): SIFT
    features ``n_features`` at ``detect_scale`` of the resolution, or less where that would
    give a long side above ``detect_max_side_px`` (the coarse homography they give is only
    the prediction of the full-resolution LK; 2048x1536 frames: 0.25), ``fallback_features`` at
    full resolution, Lowe ``ratio``; the LK grid of ``klt_points`` (``klt_ncc_min`` NCC,
    ``klt_fb_max_px`` forward-backward px) with ``refine``, and from scratch with
    ``klt_fallback``; a homography needs ``min_inliers`` within ``ransac_px`` and an inlier
    RMSE <= ``max_rmse_px``."""

    min_inliers: int = 30
    max_rmse_px: float = 1.5
    ransac_px: float = 1.5
    ratio: float = 0.8
    n_features: int = 1000
    fallback_features: int = 5000
    klt_fallback: bool = True
    klt_points: int = 1500
    detect_scale: float = 0.5
    detect_max_side_px: int = 512
    refine: bool = True
    klt_ncc_min: float = 0.7
    klt_fb_max_px: float = 0.5


def estimate_homographies(
    load_gray: Callable[[int], np.ndarray],
    n_frames: int,
    ref_index: int = 0,
    *,
    mask: np.ndarray | None = None,
    options: StabilizeOptions | None = None,
    **changes,
) -> pd.DataFrame:
    """Homography of each frame to the reference frame.

        load_gray(i) -> (H, W) uint8 of frame i; ``mask`` (H, W) bool, True = stable usable area
        (moving zone, sky and banner set False). Images are contrast-normalised (CLAHE). Fast
        path (``refine``): SIFT features (``n_features``) detected at ``detect_scale`` of the
        resolution (at most ``detect_max_side_px`` long; reference features computed once)
        give a coarse homography (when they fail,
    LK of a stable-area grid on ~512 px wide copies does, and the method is then "klt"); a grid of
        ``klt_points`` in the stable area is then tracked reference -> frame at full resolution
        by Lucas-Kanade from that prediction, and the homography refitted (RANSAC ``ransac_px``
        + least squares on the inliers): method "sift+klt". When that fails, full-resolution
        SIFT matching (``fallback_features``, ratio test; method "sift") and, with
        ``klt_fallback``, LK of the grid
        from scratch (method "klt") are tried.

        Returns one row per frame: frame, h00..h22 (H maps frame px -> reference px; identity
        for the reference), n_inliers, rmse_px (inlier RMS, px), method, ok, reason. Frames that
        cannot be stabilised get ok=False, a reason and NaN coefficients when no homography was
        found; they are never silently used.
    """
    o = replace(options or StabilizeOptions(), **changes)
    if not 0 <= ref_index < n_frames:
        raise InputError(
            f"ref_index {ref_index} outside 0..{n_frames - 1}", key="stabilize.ref_index"
        )
    if not 0 < o.detect_scale <= 1:
        raise InputError(
            f"expected 0 < detect_scale <= 1, got {o.detect_scale}", key="stabilize.detect_scale"
        )
    if o.detect_max_side_px < 64:
        raise InputError(
            f"expected detect_max_side_px >= 64, got {o.detect_max_side_px}",
            key="stabilize.detect_max_side_px",
        )
    clahe = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8))
    ref = clahe.apply(load_gray(ref_index))
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != ref.shape[:2]:
            raise InputError(
                f"mask shape {mask.shape} does not match the reference frame {ref.shape[:2]}",
                key="stabilize.mask",
            )
    h, w = ref.shape
    seed_scale = min(o.detect_scale, o.detect_max_side_px / max(h, w))
    cache: dict = {}

    def ref_features(scale):
        if scale not in cache:
            m = None if mask is None else _resize(mask.astype(np.uint8), scale) > 0
            pts, desc = _features(
                _resize(ref, scale),
                m,
                o.n_features if scale == seed_scale and o.refine else o.fallback_features,
            )
            cache[scale] = (pts / scale, desc)
        return cache[scale]

    def ref_grid():
        if "grid" not in cache:
            g = grid_queries(w, h, o.klt_points, mask=mask, margin=16)
            cache["grid"] = (g, patches(ref, g, 10))
        return cache["grid"]

    def frame_features(img, scale):
        m = None if mask is None else _resize(mask.astype(np.uint8), scale) > 0
        pts, desc = _features(
            _resize(img, scale),
            m,
            o.n_features if scale == seed_scale and o.refine else o.fallback_features,
        )
        return pts / scale, desc

    state: dict = {}

    def coarse_lk(img):
        """Homography (full-res px) from LK of a stable-area grid at ~512 px width."""
        sc = min(1.0, 512.0 / max(h, w))
        if "coarse" not in cache:
            small_ref = _resize(ref, sc)
            sm = None if mask is None else _resize(mask.astype(np.uint8), sc) > 0
            g = grid_queries(small_ref.shape[1], small_ref.shape[0], 600, mask=sm, margin=12)
            cache["coarse"] = (small_ref, g, patches(small_ref, g, 7))
        small_ref, g, _ = cache["coarse"]
        src, dst = _klt_pairs(_resize(img, sc), small_ref, g, fb_max_px=0.5, ncc_min=0.5)
        Hs, n_l, _ = _fit(src, dst, 1.0) if len(src) >= 4 else (None, len(src), np.nan)
        if Hs is None or n_l < max(o.min_inliers, 4):
            return None, n_l
        S = np.diag([sc, sc, 1.0])
        return np.linalg.inv(S) @ Hs @ S, n_l

    def pairs(method, img):
        if method == "sift+klt":
            fp, fd = frame_features(img, seed_scale)
            rp, rd = ref_features(seed_scale)
            pr = _match(fd, rd, o.ratio)
            Hc, n_c, _ = _fit(fp[pr[:, 0]], rp[pr[:, 1]], o.ransac_px / seed_scale)
            if Hc is None or n_c < max(o.min_inliers, 4):
                # descriptors defeated (shadows, light): coarse LK on a small image instead
                Hc, n_l = coarse_lk(img) if o.klt_fallback else (None, 0)
                if Hc is None:
                    return None, (
                        f"coarse sift: {n_c} inliers (< {o.min_inliers}); "
                        f"coarse klt: {n_l} inliers (< {o.min_inliers})"
                    )
                state["coarse"] = f"coarse sift: {n_c} inliers (< {o.min_inliers}), coarse klt used"
            grid, grid_patches = ref_grid()
            guess = apply_homography(np.linalg.inv(Hc), grid)
            return _klt_pairs(
                img,
                ref,
                grid,
                o.klt_fb_max_px,
                o.klt_ncc_min,
                guess=guess,
                ref_patches=grid_patches,
            ), None
        if method == "sift":
            fp, fd = frame_features(img, 1.0)
            rp, rd = ref_features(1.0)
            pr = _match(fd, rd, o.ratio)
            return (fp[pr[:, 0]], rp[pr[:, 1]]), None
        grid, grid_patches = ref_grid()
        return _klt_pairs(
            img, ref, grid, o.klt_fb_max_px, o.klt_ncc_min, ref_patches=grid_patches
        ), None

    methods = (["sift+klt"] if o.refine else []) + ["sift"] + (["klt"] if o.klt_fallback else [])
    rows = []
    for i in range(n_frames):
        row = {
            "frame": i,
            **{c: np.nan for c in H_COLUMNS},
            "n_inliers": 0,
            "rmse_px": np.nan,
            "method": "",
            "ok": False,
            "reason": "",
        }
        if i == ref_index:
            row.update(
                dict(zip(H_COLUMNS, np.eye(3).ravel())),
                n_inliers=len(ref_features(seed_scale if o.refine else 1.0)[0]),
                rmse_px=0.0,
                method="reference",
                ok=True,
                reason="reference",
            )
            rows.append(row)
            continue
        try:
            img = load_gray(i)
        except Exception as exc:  # unreadable frame: reported, not fatal
            row["reason"] = f"unreadable: {exc}"
            rows.append(row)
            continue
        if img is None or img.shape[:2] != ref.shape[:2]:
            row["reason"] = (
                f"size {None if img is None else img.shape[:2]} differs from reference "
                f"{ref.shape[:2]}"
            )
            rows.append(row)
            continue
        img = clahe.apply(img)
        reasons = []
        for method in methods:
            state.clear()
            got, why = pairs(method, img)
            if "coarse" in state:
                reasons.append(state["coarse"])
                method = "klt"
            if got is None:
                reasons.append(why)
                continue
            src, dst = got
            if len(src) < max(o.min_inliers, 4):
                reasons.append(f"{method}: only {len(src)} matches (< {o.min_inliers})")
                continue
            H, n_in, rmse = _fit(src, dst, o.ransac_px)
            if H is None:
                reasons.append(f"{method}: RANSAC found no homography")
                continue
            if n_in < o.min_inliers:
                reasons.append(f"{method}: {n_in} inliers (< {o.min_inliers})")
            elif not rmse <= o.max_rmse_px:
                reasons.append(f"{method}: inlier RMSE {rmse:.2f} px (> {o.max_rmse_px})")
            elif np.linalg.det(H[:2, :2]) <= 0:
                reasons.append(f"{method}: degenerate homography (orientation flip)")
            else:
                row.update(
                    dict(zip(H_COLUMNS, H.ravel())),
                    n_inliers=n_in,
                    rmse_px=rmse,
                    method=method,
                    ok=True,
                    reason="; ".join(reasons + ["ok"]),
                )
                break
            if not row["method"] or n_in > row["n_inliers"]:  # keep the best failed attempt
                row.update(
                    dict(zip(H_COLUMNS, H.ravel())), n_inliers=n_in, rmse_px=rmse, method=method
                )
        if not row["ok"]:
            row["reason"] = "; ".join(reasons)
        rows.append(row)
    df = pd.DataFrame(rows)
    df["n_inliers"] = df["n_inliers"].astype(int)
    df["ok"] = df["ok"].astype(bool)
    return df
