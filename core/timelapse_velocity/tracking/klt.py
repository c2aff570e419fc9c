"""Classical default tracker: pyramidal Lucas-Kanade with forward-backward check, frame-0
anchoring and template re-detection after fog / snow frames.

Per frame t (images brightness-normalised once each, so global gain/offset changes do
not matter):
1. points seen in frame t-1 are tracked t-1 -> t by LK (cv2.calcOpticalFlowPyrLK),
   checked backwards (forward-backward error > ``fb_max_px`` -> FLAG_FB_FAIL) and by the
   normalised cross-correlation (NCC) with their frame-0 or last-good template (the
   forward pass starts at the prediction and uses ``chain_levels`` pyramid levels, the
   backward check all ``back_levels``: fewer backward levels confirm wrong tracks in fog);
   a point failing only the NCC check (snow dusting, shadows) is still accepted when its
   step agrees with the median step of its nearest accepted neighbours (``coherence_px``,
   NCC >= ``coherence_ncc_min``); forward-backward failures are retried once from the
   neighbours' median step;
2. every alive point is then tracked by LK directly from frame 0 (accepted points at full
   resolution only, missing ones on the whole pyramid): this refines
   accepted points within ``anchor_max_jump_px`` (no drift accumulates over the batch) and
   recovers missing ones at the position predicted from their recent velocity
   (forward-backward and NCC checked);
3. points that missed only frame t-1 are tracked t-2 -> t; what is still missing is
   searched by template matching (TM_CCOEFF_NORMED against the frame-0 and last-good
   templates, sub-pixel parabola peak) in a window around the prediction; a point missing
   for more than ``max_gap`` frames is given up;
4. a frame where fewer than ``min_frame_fraction`` of the points pass is unusable as a
   whole (fog, snow): FLAG_UNSTABLE_FRAME for all its points.
A point recovered after a gap gets positions linearly interpolated in time in the frames it
missed (FLAG_INTERPOLATED); never recovered -> NaN + FLAG_LOST. ``quality`` is the NCC with
the frame-0 template clipped to 0..1 (0 where interpolated or lost).

Pixels are (x, y) = (column, row), origin at the centre of the top-left pixel.
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from ..errors import InputError, TrackingError
from .base import FLAG_FB_FAIL, FLAG_INTERPOLATED, FLAG_LOST, FLAG_UNSTABLE_FRAME, TrackResult

DEFAULT_OPTIONS: dict = {
    "win": 21,                  # LK window (px, odd)
    "levels": 3,                # pyramid levels above full resolution
    "lk_iterations": 15,        # LK iterations per level (stop earlier at 0.01 px)
    "fb_max_px": 0.75,          # forward-backward error above this -> FLAG_FB_FAIL
    "ncc_min": 0.4,             # accept an LK result when NCC with a template >= this
    "recover_ncc": 0.5,         # accept an LK recovery of a missing point when NCC >= this
    "redetect_ncc": 0.6,        # accept a template re-detection when its NCC peak >= this
    "template_half": 10,        # template = (2 half + 1)^2 px
    "search_px": 16,            # search radius / largest jump from the prediction (px) + motion/2
    "template_update_ncc": 0.3, # a patch becomes the "last good" template above this NCC
    "coherence_px": 0.75,       # low-NCC LK result accepted when its step agrees with the
                                # median step of its accepted neighbours within this (px)
    "coherence_ncc_min": 0.2,   # ... and its NCC with a template is at least this (fog guard)
    "coherence_neighbours": 8,  # neighbours (nearest in frame 0) for the coherence check
    "coherence_radius_px": 80.0,  # neighbours farther than this (frame-0 px) are ignored
    "anchor": True,             # refine each position by LK directly from frame 0
    "anchor_max_jump_px": 1.5,  # the anchored position must stay this close to the chained one
    "chain_levels": 2,          # pyramid levels of the frame-to-frame LK (<= levels); it starts
                                # at the position predicted from the point's last step
    "back_levels": 3,           # pyramid levels of the backward check (<= levels)
    "anchor_fb": False,         # forward-backward check of the anchor refinement too (slower)
    "normalize": "local",       # "local" (mean/std), "clahe" or "none"
    "norm_size": 15,            # box size (px, >= 12) of the local normalisation
    "min_frame_fraction": 0.3,  # below this share of points passing, a frame is unusable
    "max_gap": 4,               # give up a point missing for more frames than this (None: never)
    "threads": 1,               # >1: LK calls with many points are split over this many threads
                                # (capped by cv2.getNumThreads(); pays only on idle cores)
    "thread_min_points": 400,   # ... when they have at least this many points
}


def normalize_frame(gray: np.ndarray, mode: str = "local", size: int = 15) -> np.ndarray:
    """Brightness-normalised copy of an (H, W) uint8 image (robust to gain/offset changes).

    "local": 128 + 40 (I - local mean) / (local std + 2), with mean and std over ``size`` px
    boxes estimated at 1/4 resolution (a smooth gain/offset field); "clahe": OpenCV CLAHE.
    (LK gets the normalised image itself: opencv-python 5.1 refuses the pyramid returned
    by cv2.buildOpticalFlowPyramid, as tuple or list, with or without derivatives -
    "prevImg is not a numerical tuple" - so each LK call builds its own.)
    """
    import cv2

    if mode == "none":
        return np.ascontiguousarray(gray)
    if mode == "clahe":
        return cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(gray)
    if mode != "local":
        raise InputError(f"unknown normalize mode {mode!r}; expected 'local', 'clahe' or 'none'",
                         key="tracking.normalize")
    # gain and offset are smooth fields: estimate them at 1/4 resolution, apply at full
    h, w = gray.shape
    f_small = cv2.resize(gray, (max(1, w // 4), max(1, h // 4)), interpolation=cv2.INTER_AREA)
    f_small = f_small.astype(np.float32)
    k = max(3, size // 4)
    mean = cv2.boxFilter(f_small, -1, (k, k), borderType=cv2.BORDER_REFLECT)
    sq = cv2.sqrBoxFilter(f_small, -1, (k, k), borderType=cv2.BORDER_REFLECT)
    std = np.sqrt(np.maximum(sq - mean * mean, 0.0))
    gain = 40.0 / (std + 2.0)
    offset = 128.0 - mean * gain
    gain = cv2.resize(gain, (w, h), interpolation=cv2.INTER_LINEAR)
    offset = cv2.resize(offset, (w, h), interpolation=cv2.INTER_LINEAR)
    out = cv2.multiply(gray, gain, dtype=cv2.CV_32F)
    return cv2.add(out, offset, dtype=cv2.CV_8U)


def _patches(image: np.ndarray, xy: np.ndarray, half: int) -> np.ndarray:
    """(n, 2T+1, 2T+1) float32 sub-pixel patches centred on xy (border replicated)."""
    import cv2

    size = (2 * half + 1, 2 * half + 1)
    out = np.empty((len(xy), size[1], size[0]), np.float32)
    for i, (x, y) in enumerate(xy):
        out[i] = cv2.getRectSubPix(image, size, (float(x), float(y)), patchType=cv2.CV_32F)
    return out


def _ncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Zero-mean normalised cross-correlation of stacks (n, h, w) -> (n,) in -1..1."""
    a = a.reshape(len(a), -1)
    b = b.reshape(len(b), -1)
    a = a - a.mean(axis=1, keepdims=True)
    b = b - b.mean(axis=1, keepdims=True)
    den = np.sqrt((a * a).sum(axis=1) * (b * b).sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        r = (a * b).sum(axis=1) / den
    return np.where(den > 1e-6, r, 0.0)


def _unit(p: np.ndarray) -> np.ndarray:
    """Stack of patches (n, h, w) -> (n, h*w) float32 rows with zero mean and unit norm
    (all-zero rows for flat patches), so that the NCC of two patches is one dot product."""
    a = p.reshape(len(p), -1).astype(np.float32)
    a = a - a.mean(axis=1, keepdims=True)
    ss = np.einsum("ij,ij->i", a, a)
    scale = np.where(ss > 1e-6, 1.0 / np.sqrt(np.maximum(ss, 1e-12)), 0.0).astype(np.float32)
    return a * scale[:, None]


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of (n, k) arrays -> (n,) float64."""
    return np.einsum("ij,ij->i", a, b).astype(np.float64)


def _subpixel_peak(res: np.ndarray) -> tuple[float, float, float]:
    """Location (x, y) and value of the maximum of a correlation map, parabola-refined."""
    import cv2

    _, peak, _, (px, py) = cv2.minMaxLoc(res)
    dx = dy = 0.0
    if 0 < px < res.shape[1] - 1:
        l, c, r = res[py, px - 1], res[py, px], res[py, px + 1]
        d = l - 2 * c + r
        if d < 0:
            dx = float(np.clip(0.5 * (l - r) / d, -0.5, 0.5))
    if 0 < py < res.shape[0] - 1:
        u, c, b = res[py - 1, px], res[py, px], res[py + 1, px]
        d = u - 2 * c + b
        if d < 0:
            dy = float(np.clip(0.5 * (u - b) / d, -0.5, 0.5))
    return px + dx, py + dy, float(peak)


class KLTTracker:
    """Pyramidal Lucas-Kanade tracker with re-detection; options: see ``DEFAULT_OPTIONS``."""

    def __init__(self, **options):
        unknown = set(options) - set(DEFAULT_OPTIONS)
        if unknown:
            raise InputError(f"unknown KLT options {sorted(unknown)}; expected some of "
                             f"{sorted(DEFAULT_OPTIONS)}", key="tracking")
        self.options = {**DEFAULT_OPTIONS, **options}
        self.stats: list[dict] = []
        if self.options["win"] % 2 == 0:
            self.options["win"] += 1

    # -- helpers -------------------------------------------------------------------
    def _lk(self, img0, img1, p0, p1_guess, max_level=None):
        """LK p0 -> p1 (n, 2) px from the guess; large calls are split over ``threads``
        threads (cv2 releases the GIL; every point is tracked independently, so the result
        is identical to one call)."""
        import cv2

        o = self.options
        win = (o["win"], o["win"])
        level = o["levels"] if max_level is None else max_level
        a = p0.astype(np.float32).reshape(-1, 1, 2)
        b = p1_guess.astype(np.float32).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, o["lk_iterations"], 0.01)

        def run(sl):
            p1, st, _ = cv2.calcOpticalFlowPyrLK(img0, img1, a[sl], b[sl].copy(), winSize=win,
                                                 maxLevel=level, criteria=crit,
                                                 flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
            return p1.reshape(-1, 2), st.reshape(-1)

        k = max(1, min(int(o["threads"]), cv2.getNumThreads()))
        n = len(a)
        if k > 1 and n >= o["thread_min_points"]:
            bounds = np.linspace(0, n, k + 1).astype(int)
            parts = list(self._pool().map(run, [slice(bounds[i], bounds[i + 1]) for i in range(k)]))
            p1 = np.concatenate([x[0] for x in parts])
            st = np.concatenate([x[1] for x in parts])
        else:
            p1, st = run(slice(0, n))
        return p1.astype(np.float64), st.astype(bool)

    def __getstate__(self):
        # picklable for process pools / Dask: the thread pool is recreated on demand
        state = dict(self.__dict__)
        state.pop("_executor", None)
        return state

    def _pool(self):
        from concurrent.futures import ThreadPoolExecutor

        if getattr(self, "_executor", None) is None:
            self._executor = ThreadPoolExecutor(max_workers=max(1, int(self.options["threads"])))
        return self._executor

    @staticmethod
    def _inside(p, w, h):
        return np.isfinite(p).all(axis=1) & (p[:, 0] >= 0) & (p[:, 0] <= w - 1) \
            & (p[:, 1] >= 0) & (p[:, 1] <= h - 1)

    def _lk_fb(self, img0, img1, p0, guess, max_level=None, back_level=None):
        """Forward LK p0 -> p1 and backward check; returns p1, ok, fb error (px).

        The backward pass starts at p0 and only has to cover the forward-backward error; it
        runs on at most ``back_levels`` pyramid levels (fewer: cheaper, but a wrong
        forward result in a degraded frame is then more often confirmed)."""
        p1, st1 = self._lk(img0, img1, p0, guess, max_level)
        if back_level is None:
            back_level = self.options["levels"] if max_level is None else max_level
        pb, st2 = self._lk(img1, img0, p1, p0, min(back_level, self.options["back_levels"]))
        fb = np.linalg.norm(pb - p0, axis=1)
        return p1, st1 & st2 & np.isfinite(fb), fb

    # -- main ----------------------------------------------------------------------
    def track(self, frames: Sequence[np.ndarray], queries: np.ndarray, *,
              progress: Callable[[int, int], None] | None = None) -> TrackResult:
        """Track queries (N, 2) px of frame 0 through frames (S of (H, W) uint8) -> TrackResult.

        Per-frame counters of the run are left in ``self.stats`` (list of dicts).
        """
        o = self.options
        self.stats = []
        if len(frames) < 1:
            raise TrackingError("no frames to track")
        frames = [np.asarray(f) for f in frames]
        h, w = frames[0].shape[:2]
        for i, f in enumerate(frames):
            if f.ndim != 2 or f.dtype != np.uint8:
                raise InputError(f"frame {i}: expected (H, W) uint8 grey, got {f.shape} {f.dtype}",
                                 key="frames")
            if f.shape != (h, w):
                raise InputError(f"frame {i}: size {f.shape} differs from frame 0 {(h, w)}", key="frames")
        q = np.asarray(queries, dtype=np.float64).reshape(-1, 2)
        s, n = len(frames), len(q)
        xy = np.full((s, n, 2), np.nan)
        quality = np.zeros((s, n), np.float32)
        flags = np.zeros((s, n), np.uint8)
        inside = np.isfinite(q).all(axis=1) & (q[:, 0] >= 0) & (q[:, 0] <= w - 1) \
            & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)
        xy[0, inside] = q[inside]
        quality[0, inside] = 1.0
        flags[:, ~inside] = FLAG_LOST
        if s == 1 or n == 0:
            return TrackResult(xy, quality, flags)

        half = o["template_half"]
        norm: dict[int, np.ndarray] = {}

        def get_norm(t):
            if t not in norm:
                norm[t] = normalize_frame(frames[t], o["normalize"], o["norm_size"])
            return norm[t]

        alive = inside.copy()                 # still worth searching for
        last_t = np.zeros(n, int)
        last_p = q.copy()
        vel = np.zeros((n, 2))
        tmpl0 = np.zeros((n, 2 * half + 1, 2 * half + 1), np.float32)
        tmpl0[inside] = _patches(get_norm(0), q[inside], half)
        tmpl_last = tmpl0.copy()
        z0 = _unit(tmpl0)                     # unit rows of the templates (NCC = dot product)
        zl = z0.copy()

        def best_ncc(sel, patch):
            """max NCC of patches (m, h, w) with the frame-0 / last-good templates of sel."""
            pz = _unit(patch)
            return np.maximum(_dot(z0[sel], pz), _dot(zl[sel], pz))

        for t in range(1, s):
            idx_alive = np.flatnonzero(alive)
            new_p = np.full((n, 2), np.nan)
            accepted = np.zeros(n, bool)
            ncc0 = np.zeros(n)
            fb_fail = np.zeros(n, bool)
            img_t = get_norm(t)
            # 1) LK from the previous frame, forward-backward checked
            idx = idx_alive[last_t[idx_alive] == t - 1]
            if len(idx):
                guess = last_p[idx] + vel[idx]
                p1, ok, fb = self._lk_fb(get_norm(t - 1), img_t, last_p[idx], guess,
                                         max_level=min(o["chain_levels"], o["levels"]),
                                         back_level=o["levels"])
                limit = o["search_px"] + 0.5 * np.linalg.norm(vel[idx], axis=1)
                jump_ok = np.linalg.norm(p1 - guess, axis=1) <= limit
                fb_ok = ok & (fb <= o["fb_max_px"]) & self._inside(p1, w, h) & jump_ok
                fb_fail[idx[~fb_ok]] = True
                new_p[idx[fb_ok]] = p1[fb_ok]
                accepted[idx[fb_ok]] = True
            # 2) appearance check against the frame-0 and last-good templates
            idx = np.flatnonzero(accepted)
            if len(idx):
                patch = _patches(img_t, new_p[idx], half)
                best = best_ncc(idx, patch)
                accepted[idx[best < o["ncc_min"]]] = False
            n_lk_ok = len(idx)
            n_ncc_ok = int(accepted.sum())
            # 2b) appearance changed (snow dusting, shadows) but LK is forward-backward
            #     consistent: accept when the step agrees with the accepted neighbours'
            n_coherent = 0
            doubt = idx[~accepted[idx]]
            if len(doubt):
                doubt = doubt[best[~accepted[idx]] >= o["coherence_ncc_min"]]
            if len(doubt) and o["coherence_px"] and n_ncc_ok >= 10:
                good = self._coherent(q, doubt, np.flatnonzero(accepted), new_p - last_p)
                accepted[doubt[good]] = True
                n_coherent = int(good.sum())
            # 2c) forward-backward failures: retry once from the neighbours' median step
            retry = np.flatnonzero(fb_fail & (last_t == t - 1))
            if len(retry) and o["coherence_px"] and accepted.sum() >= 10:
                ref = np.flatnonzero(accepted)
                med = self._neighbour_step(q, retry, ref, new_p - last_p)
                have = np.isfinite(med).all(axis=1)
                retry, med = retry[have], med[have]
                if len(retry):
                    guess = last_p[retry] + med
                    p1, ok, fb = self._lk_fb(get_norm(t - 1), img_t, last_p[retry], guess, max_level=1)
                    ok &= (fb <= o["fb_max_px"]) & self._inside(p1, w, h) \
                        & (np.linalg.norm(p1 - guess, axis=1) <= o["coherence_px"] + 0.25 * np.linalg.norm(med, axis=1))
                    if ok.any():
                        patch = _patches(img_t, p1[ok], half)
                        c = best_ncc(retry[ok], patch)
                        ok[np.flatnonzero(ok)[c < o["coherence_ncc_min"]]] = False
                    new_p[retry[ok]] = p1[ok]
                    accepted[retry[ok]] = True
                    fb_fail[retry[ok]] = False
                    n_coherent += int(ok.sum())
            # 3) anchor: LK straight from frame 0, in one call for every alive point: refines
            #    accepted points (no drift accumulation) and recovers the rest at their
            #    predicted position (appearance-checked)
            n_anchor_found = 0
            idx = np.flatnonzero(alive) if o["anchor"] else np.zeros(0, int)
            if len(idx):
                gaps = t - last_t[idx]
                pred = last_p[idx] + vel[idx] * gaps[:, None]
                was_ok = accepted[idx]
                start = np.where(was_ok[:, None], new_p[idx], pred)
                # accepted points start within a pixel or two: full resolution only; the
                # missing ones (predicted start) get the whole pyramid
                pa = np.full((len(idx), 2), np.nan)
                ok = np.zeros(len(idx), bool)
                fb = np.zeros(len(idx))
                for sel, level in ((was_ok, 0), (~was_ok, None)):
                    if not sel.any():
                        continue
                    if o["anchor_fb"]:
                        pa[sel], ok[sel], fb[sel] = self._lk_fb(get_norm(0), img_t, q[idx[sel]],
                                                               start[sel], max_level=level)
                    else:
                        pa[sel], ok[sel] = self._lk(get_norm(0), img_t, q[idx[sel]], start[sel], level)
                # refinements of accepted points are bounded by anchor_max_jump_px (their
                # chained position passed all checks); only recoveries get the backward check
                if not o["anchor_fb"]:
                    part = ~was_ok & ok
                    if part.any():
                        pb, st2 = self._lk(img_t, get_norm(0), pa[part], q[idx[part]],
                                           min(o["back_levels"], o["levels"]))
                        fb[part] = np.linalg.norm(pb - q[idx[part]], axis=1)
                        ok[part] &= st2
                ok &= (fb <= o["fb_max_px"]) & self._inside(pa, w, h)
                jump = np.linalg.norm(pa - start, axis=1)
                refine = was_ok & ok & (jump <= o["anchor_max_jump_px"])
                new_p[idx[refine]] = pa[refine]
                far = o["search_px"] + 0.5 * np.linalg.norm(vel[idx], axis=1) * gaps
                rec = ~was_ok & ok & (jump <= far)
                if rec.any():
                    patch = _patches(img_t, pa[rec], half)
                    c = best_ncc(idx[rec], patch)
                    good = c >= o["recover_ncc"]
                    new_p[idx[rec][good]] = pa[rec][good]
                    accepted[idx[rec][good]] = True
                    n_anchor_found = int(good.sum())
            # 3b) still missing after one missed frame (fog, a passing cloud): LK from frame
            #     t-2 to the prediction (one call; longer gaps are left to the template search)
            n_gap_found = 0
            miss = np.flatnonzero(alive & ~accepted & (last_t == t - 2))
            for r in ([t - 2] if len(miss) >= 10 else []):
                sel = miss
                pred = last_p[sel] + vel[sel] * (t - r)
                p1, ok, fb = self._lk_fb(get_norm(int(r)), img_t, last_p[sel], pred)
                far = o["search_px"] + 0.5 * np.linalg.norm(vel[sel], axis=1) * (t - r)
                ok &= (fb <= o["fb_max_px"]) & self._inside(p1, w, h) \
                    & (np.linalg.norm(p1 - pred, axis=1) <= far)
                if ok.any():
                    patch = _patches(img_t, p1[ok], half)
                    c = best_ncc(sel[ok], patch)
                    good = sel[ok][c >= o["recover_ncc"]]
                    new_p[good] = p1[ok][c >= o["recover_ncc"]]
                    accepted[good] = True
                    n_gap_found += len(good)
            # 4) template re-detection (frame-0 and last-good templates) of what is still
            #    missing, in a window around the position predicted from the recent velocity
            lost_idx = np.flatnonzero(alive & ~accepted)
            n_redetected = 0
            if len(lost_idx):
                found, cand = self._redetect(lost_idx, t, img_t, last_t, last_p, vel, tmpl0, tmpl_last, w, h)
                sel = lost_idx[found]
                new_p[sel] = cand[found]
                accepted[sel] = True
                n_redetected = len(sel)
            patch_t = np.zeros((n, 2 * half + 1, 2 * half + 1), np.float32)
            idx = np.flatnonzero(accepted)
            if len(idx):
                patch_t[idx] = _patches(img_t, new_p[idx], half)
                pz_t = _unit(patch_t[idx])
                ncc0[idx] = _dot(z0[idx], pz_t)
            # 5) a frame where too few points pass is unusable as a whole
            n_alive = max(len(idx_alive), 1)
            unstable = len(idx_alive) >= 10 and accepted[idx_alive].sum() < o["min_frame_fraction"] * n_alive
            self.stats.append({"frame": t, "n_alive": len(idx_alive), "n_lk_ok": n_lk_ok,
                               "n_appearance_ok": n_ncc_ok,
                               "n_coherent": n_coherent, "n_redetected": n_redetected,
                               "n_anchor_recovered": n_anchor_found,
                               "n_gap_recovered": n_gap_found, "n_accepted": int(accepted.sum()),
                               "unstable": bool(unstable)})
            if unstable:
                accepted[:] = False
                flags[t] |= FLAG_UNSTABLE_FRAME
            flags[t, fb_fail] |= FLAG_FB_FAIL
            # 6) commit accepted points, interpolate the frames they missed
            idx = np.flatnonzero(accepted)
            if len(idx):
                r = last_t[idx]
                xy[t, idx] = new_p[idx]
                quality[t, idx] = np.clip(ncc0[idx], 0, 1)
                gap = t - r
                for g in np.unique(gap[gap > 1]):
                    sel = idx[gap == g]
                    r0 = t - g
                    for k in range(1, g):
                        a = k / g
                        xy[r0 + k, sel] = (1 - a) * last_p[sel] + a * new_p[sel]
                        flags[r0 + k, sel] |= FLAG_INTERPOLATED
                        flags[r0 + k, sel] &= np.uint8(~FLAG_LOST & 0xFF)
                vel[idx] = (new_p[idx] - last_p[idx]) / gap[:, None]
                last_t[idx] = t
                last_p[idx] = new_p[idx]
                # the last-good template follows slow appearance change (moving, deforming
                # ground); patches of degraded frames (fog) correlate poorly and are not kept
                best = np.maximum(ncc0[idx], _dot(zl[idx], pz_t))
                keep = best >= o["template_update_ncc"]
                upd = idx[keep]
                tmpl_last[upd] = patch_t[upd]
                zl[upd] = pz_t[keep]
            missed = alive & ~accepted
            flags[t, missed] |= FLAG_LOST   # provisional; cleared if interpolated later
            if o["max_gap"] is not None:
                alive &= (t - last_t) <= o["max_gap"]
            # free normalised frames no longer referenced
            keep = {0, t - 1, t}
            for k in [k for k in norm if k not in keep]:
                del norm[k]
            if progress is not None:
                progress(t, s - 1)
        return TrackResult(xy, quality, flags)

    def _coherent(self, q, doubt, ref, step):
        """Points ``doubt`` whose step (px) is within ``coherence_px`` of the median step of
        their nearest accepted neighbours ``ref`` (neighbourhood in frame-0 px ``q``)."""
        o = self.options
        med = self._neighbour_step(q, doubt, ref, step)
        dev = np.linalg.norm(step[doubt] - med, axis=1)
        limit = o["coherence_px"] + 0.25 * np.linalg.norm(med, axis=1)  # strain: relative part
        return np.isfinite(dev) & (dev <= limit)

    def _neighbour_step(self, q, idx, ref, step):
        """Median step (n, 2) px of the nearest ``ref`` points of each ``idx`` point (frame-0
        neighbourhood ``q``); NaN where fewer than 3 lie within ``coherence_radius_px``."""
        import warnings

        from scipy.spatial import cKDTree

        o = self.options
        k = min(o["coherence_neighbours"], len(ref))
        dist, nb = cKDTree(q[ref]).query(q[idx], k=k, distance_upper_bound=o["coherence_radius_px"])
        dist, nb = dist.reshape(len(idx), k), nb.reshape(len(idx), k)
        have = np.isfinite(dist)
        steps = np.where(have[..., None], step[ref][np.minimum(nb, len(ref) - 1)], np.nan)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(steps, axis=1)
        med[have.sum(axis=1) < 3] = np.nan
        return med

    def _redetect(self, idx, t, img_t, last_t, last_p, vel, tmpl0, tmpl_last, w, h):
        """Template search in frame t for points idx -> (found (n,) bool, positions (n, 2))."""
        import cv2

        o = self.options
        half = o["template_half"]
        n = len(idx)
        found = np.zeros(n, bool)
        cand = np.full((n, 2), np.nan)
        gaps = t - last_t[idx]
        pred = last_p[idx] + vel[idx] * gaps[:, None]
        for j, i in enumerate(idx):
            if not np.isfinite(pred[j]).all():
                continue
            radius = int(np.ceil(o["search_px"] + 0.5 * np.linalg.norm(vel[i]) * gaps[j]))
            cx, cy = int(round(pred[j, 0])), int(round(pred[j, 1]))
            x0, x1 = max(cx - radius - half, 0), min(cx + radius + half + 1, w)
            y0, y1 = max(cy - radius - half, 0), min(cy + radius + half + 1, h)
            if x1 - x0 < 2 * half + 3 or y1 - y0 < 2 * half + 3:
                continue
            window = img_t[y0:y1, x0:x1].astype(np.float32)
            best_res, best_peak = None, -1.0
            templates = (tmpl0[i],) if last_t[i] == 0 else (tmpl0[i], tmpl_last[i])
            for tmpl in templates:
                res = cv2.matchTemplate(window, tmpl, cv2.TM_CCOEFF_NORMED)
                peak = float(res.max())
                if peak > best_peak:
                    best_res, best_peak = res, peak
            if best_peak < o["redetect_ncc"]:
                continue
            px, py, peak = _subpixel_peak(best_res)
            best = (x0 + px + half, y0 + py + half, peak)
            if best[2] >= o["redetect_ncc"]:
                found[j] = True
                cand[j] = best[:2]
        found &= (cand[:, 0] >= 0) & (cand[:, 0] <= w - 1) & (cand[:, 1] >= 0) & (cand[:, 1] <= h - 1)
        return found, cand
