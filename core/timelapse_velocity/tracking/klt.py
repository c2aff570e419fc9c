"""Classical default tracker: pyramidal Lucas-Kanade (``lucas_kanade.py``, OpenCV's algorithm)
anchored to frame 0, with forward-backward checks, neighbour coherence and re-detection
after fog.

Images are brightness-normalised once each (local mean/std: gain/offset changes do not
matter) and their pyramids built once, frame t+1's in a background thread while frame t is
tracked (``prefetch``); frame 0's LK windows at the queries are sampled once per batch and
pyramid level (anchored passes, recoveries from frame 0). Predictions follow the camera
(``motion`` from stabilisation, plus each frame's residual global shift measured on the
points confirmed first) and each point's own motion.
Per frame t, a cascade - one cheap pass settles most points, the checks run on the rest:
1. anchored pass, points seen in t-1 or t-2: LK from frame 0 at full resolution from the
   prediction; accepted with NCC >= ``anchor_ncc`` against the frame-0 or last-good
   template and a short jump, or (seen in t-1) with NCC >= ``ncc_min`` when the step
   agrees with the median step of the nearest accepted neighbours (``coherence_px``).
   When fewer than ``reacquire_fraction`` pass, a camera jump is searched for by template
   matching at 1/4 resolution and the pass repeated;
2. chained pass, the rest seen in t-1: LK t-1 -> t, NCC >= ``ncc_min`` or neighbour
   coherence (NCC >= ``coherence_ncc_min``: snow dusting, shadows), and - only for points
   that pass the NCC - forward-backward error <= ``fb_max_px`` (else FLAG_FB_FAIL);
3. recoveries of points missing since an earlier frame: LK from frame 0 on the whole
   pyramid (``recover_tries`` usable frames per point, at least ``min_batch_points``
   points), LK from t-2, template matching (TM_CCOEFF_NORMED, frame-0 and last-good
   templates, sub-pixel peak) for points lost in unusable frames; a point missing for more
   than ``max_gap`` frames is given up;
4. a frame where fewer than ``min_frame_fraction`` of the points pass is unusable as a
   whole (fog, snow): FLAG_UNSTABLE_FRAME for all its points (the recoveries of 3 are
   skipped when the first two passes leave too few points for the frame to pass).
A point recovered after a gap gets positions linearly interpolated in time in the frames it
missed (FLAG_INTERPOLATED); never recovered -> NaN + FLAG_LOST. ``quality`` is the NCC with
the frame-0 template clipped to 0..1 (0 where interpolated or lost).

Pixels are (x, y) = (column, row), origin at the centre of the top-left pixel.
"""
from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np

from ..errors import InputError, TrackingError
from . import coherence, lucas_kanade, similarity
from .base import FLAG_FB_FAIL, FLAG_INTERPOLATED, FLAG_LOST, FLAG_UNSTABLE_FRAME, TrackResult
from .brightness import normalize_frame, quarter

DEFAULT_OPTIONS: dict = {
    "win": 21,                  # LK window (px, odd)
    "levels": 2,                # pyramid levels above full resolution (recovery passes)
    "lk_iterations": 8,         # LK iterations per level (stop earlier at lk_eps_px)
    "lk_eps_px": 0.03,          # LK stops when an iteration moves the point less than this
    "anchor_levels": 0,         # pyramid levels of the pass from frame 0 for the points seen in
                                # frame t-1 or t-2; it starts at the prediction (own motion +
                                # the camera's: ``motion`` of track() and global_motion)
    "anchor_iterations": 8,     # ... LK iterations per level
    "anchor_ncc": 0.7,          # ... accepted at once when the NCC with a template >= this
    "anchor_jump_px": 3.0,      # ... and it moved at most this far (px) + half its own motion
    "ncc_min": 0.4,             # accept an LK result when NCC with a template >= this (and it
                                # agrees with its neighbours, or passed the backward check)
    "fb_max_px": 0.75,          # forward-backward error above this -> FLAG_FB_FAIL
    "chain_levels": 1,          # pyramid levels of the frame-to-frame LK (its backward check
                                # runs on all ``levels``: with fewer, wrong tracks in fog pass)
    "recover_ncc": 0.5,         # accept an LK recovery of a missing point when NCC >= this
    "redetect_ncc": 0.6,        # accept a template re-detection when its NCC peak >= this
    "redetect_max": 200,        # at most this many template searches per frame (the points
                                # missing for the fewest frames first)
    "template_half": 10,        # template = (2 half + 1)^2 px
    "search_px": 16,            # search radius / largest jump from the prediction (px) + motion/2
    "template_update_ncc": 0.3, # a patch becomes the "last good" template above this NCC
    "coherence_px": 0.75,       # a low-NCC LK result is accepted when its step agrees with the
                                # median step of its accepted neighbours within this (px)
    "coherence_ncc_min": 0.2,   # ... and its NCC with a template is at least this (fog guard)
    "coherence_neighbours": 8,  # neighbours (nearest in frame 0) for the coherence check
    "coherence_radius_px": 80.0,  # neighbours farther than this (frame-0 px) are ignored
    "global_motion": True,      # estimate each frame's global shift (camera jitter) from the
                                # points accepted in the first pass; it predicts the others
    "reacquire_fraction": 0.2,  # fewer confirmed in the first pass: look for a camera jump
    "reacquire_points": 60,     # ... by template matching of this many of the most textured
    "reacquire_px": 64,         # ... points, within this distance (px) of their prediction
    "normalize": "local",       # "local" (mean/std), "clahe" or "none"
    "norm_size": 15,            # box size (px, >= 12) of the local normalisation
    "min_frame_fraction": 0.3,  # below this share of points passing, a frame is unusable
    "min_batch_points": 50,     # smaller sets skip the LK recovery passes (template search only)
    "recover_tries": 3,         # the LK recovery from frame 0 tries a missing point in this many
                                # usable frames (frames flagged unstable do not count) ...
    "redetect_tries": 0,        # ... the template search in this many (0: points lost in
                                # unusable frames only, e.g. fog: a point the LK passes missed
                                # in a clear frame is rarely found by it)
    "max_gap": 4,               # give up a point missing for more frames than this (None: never)
    "lk_backend": "numba",      # "numba": LK on pyramids built once per frame, frame 0's windows
                                # sampled once per batch (lucas_kanade.py); "opencv":
                                # cv2.calcOpticalFlowPyrLK (same algorithm, slower)
    "prefetch": True,           # prepare (read, normalise, pyramid) frame t+1 in a background
                                # thread while frame t is tracked
    "threads": 1,               # >1: LK calls with many points are split over this many threads
                                # (pays only on idle cores)
    "thread_min_points": 400,   # ... when they have at least this many points
}


class _FramePyramids:
    """Pyramids of a batch's normalised frames by frame index (``prepare(t)`` builds one).
    With ``background``, asking for frame t starts preparing frame t+1 in a background
    thread, so that reading, decoding and normalising it overlap the tracking of frame t
    (numba and OpenCV release the GIL)."""

    def __init__(self, prepare: Callable[[int], lucas_kanade.Pyramid], n_frames: int,
                 background: bool):
        from concurrent.futures import ThreadPoolExecutor

        self.prepare, self.n_frames = prepare, n_frames
        self.ready: dict[int, lucas_kanade.Pyramid] = {}
        self.pending: dict = {}
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="prepare") if background else None

    def __getitem__(self, t: int) -> lucas_kanade.Pyramid:
        if t not in self.ready:
            job = self.pending.pop(t, None)
            self.ready[t] = job.result() if job is not None else self.prepare(t)
        ahead = t + 1
        if (self.pool is not None and ahead < self.n_frames and ahead > max(self.ready)
                and ahead not in self.pending):
            self.pending[ahead] = self.pool.submit(self.prepare, ahead)
        return self.ready[t]

    def keep(self, frames: set) -> None:
        """Forget the prepared frames not in ``frames``."""
        for t in [t for t in self.ready if t not in frames]:
            del self.ready[t]

    def close(self) -> None:
        """Stop the background thread (a frame still being prepared is finished first)."""
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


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

    #: changes whenever results change for the same inputs (cached batches are recomputed)
    version = "5"
    #: one tracker may run several batches at once in threads (each track() call keeps its
    #: own state; the kernels release the GIL): the track stage's ``[compute] threads``
    thread_safe = True

    def __init__(self, **options):
        unknown = set(options) - set(DEFAULT_OPTIONS)
        if unknown:
            raise InputError(f"unknown KLT options {sorted(unknown)}; expected some of "
                             f"{sorted(DEFAULT_OPTIONS)}", key="tracking")
        self.options = {**DEFAULT_OPTIONS, **options}
        self.stats: list[dict] = []
        if self.options["lk_backend"] not in ("numba", "opencv"):
            raise InputError(f"unknown KLT lk_backend {self.options['lk_backend']!r}; expected "
                             "'numba' or 'opencv'", key="tracking.lk_backend")
        if self.options["win"] % 2 == 0:
            self.options["win"] += 1

    # -- helpers -------------------------------------------------------------------
    def _lk(self, pyr0, pyr1, p0, p1_guess, max_level=None, iterations=None, templates=None,
            patches=True):
        """LK p0 -> p1 (n, 2) px from the guess (pyr0/pyr1: :class:`~.lucas_kanade.Pyramid`
        of the normalised frames) -> (p1, status (n,), patches (n, 2T+1, 2T+1) float32 of
        pyr1 at p1, or None when the window is not the template size or ``patches`` is
        False). ``templates``:
        (:class:`~.lucas_kanade.Templates` of pyr0, rows) - pyr0's windows at p0 = their
        points[rows], sampled before (on any level).
        Large calls are split over ``threads`` threads (the kernels release the GIL; every
        point is tracked independently, so the result is identical to one call)."""
        o = self.options
        level = o["levels"] if max_level is None else max_level
        iters = o["lk_iterations"] if iterations is None else iterations
        a = np.ascontiguousarray(p0, np.float64).reshape(-1, 2)
        b = np.ascontiguousarray(p1_guess, np.float64).reshape(-1, 2)
        half = o["win"] // 2
        shaped = half == o["template_half"]

        if o["lk_backend"] == "opencv":
            import cv2

            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iters, o["lk_eps_px"])

            def run(sl):
                p1, st, _ = cv2.calcOpticalFlowPyrLK(
                    pyr0.image(0), pyr1.image(0), a[sl].astype(np.float32).reshape(-1, 1, 2),
                    b[sl].astype(np.float32).reshape(-1, 1, 2), winSize=(o["win"], o["win"]),
                    maxLevel=level, criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
                return p1.reshape(-1, 2).astype(np.float64), st.reshape(-1).astype(bool), None
        elif templates is not None:
            tm, rows = templates

            def run(sl):
                return tm.track(rows[sl], pyr1, b[sl], iterations=iters, eps=o["lk_eps_px"],
                                max_level=level, patches=patches)
        else:
            def run(sl):
                return lucas_kanade.track(pyr0, pyr1, a[sl], b[sl], half=half, max_level=level,
                                          iterations=iters, eps=o["lk_eps_px"], patches=patches)

        k = max(1, int(o["threads"]))
        n = len(a)
        if k > 1 and n >= o["thread_min_points"]:
            bounds = np.linspace(0, n, k + 1).astype(int)
            parts = list(self._pool().map(run, [slice(bounds[i], bounds[i + 1]) for i in range(k)]))
        else:
            parts = [run(slice(0, n))]
        if len(parts) == 1:
            p1, st, patch = parts[0]
        else:
            p1 = np.concatenate([x[0] for x in parts])
            st = np.concatenate([x[1] for x in parts])
            patch = None if parts[0][2] is None else np.concatenate([x[2] for x in parts])
        if not shaped or patch is None:
            return p1, st, None
        size = 2 * half + 1
        return p1, st, patch.reshape(n, size, size)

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

    # -- main ----------------------------------------------------------------------
    def track(self, frames: Sequence[np.ndarray], queries: np.ndarray, *,
              progress: Callable[[int, int], None] | None = None,
              motion: np.ndarray | None = None) -> TrackResult:
        """Track queries (N, 2) px of frame 0 through frames (a sequence of S (H, W) uint8
        images, read in order as needed) -> TrackResult.

        ``motion``: optional (S, 3, 3) homographies frame-0 px -> frame-t px, the camera's
        motion as far as known (e.g. from stabilisation); predictions follow it, so camera
        jumps beyond the LK capture range do not lose the points.

        Per-frame counters of the run are left in ``self.stats`` (list of dicts), the
        seconds spent in each step of the frame loop in ``self.seconds``.
        """
        opened: list[_FramePyramids] = []     # closed here, also on errors: no thread left
        try:
            return self._track(frames, queries, progress, motion, opened)
        finally:
            for pyramids in opened:
                pyramids.close()

    def _track(self, frames, queries, progress, motion, opened) -> TrackResult:
        """:meth:`track`'s work; the batch's :class:`_FramePyramids` is appended to
        ``opened`` (a call's own list: one tracker may run several batches at once, e.g. in
        the threads of a Dask worker)."""
        o = self.options
        self.stats = []
        if len(frames) < 1:
            raise TrackingError("no frames to track")
        # frames are read when first needed (a lazily decoding sequence overlaps decoding
        # with tracking) and checked then
        first = np.asarray(frames[0])
        h, w = first.shape[:2]

        def frame(i):
            f = first if i == 0 else np.asarray(frames[i])
            if f.ndim != 2 or f.dtype != np.uint8:
                raise InputError(f"frame {i}: expected (H, W) uint8 grey, got {f.shape} {f.dtype}",
                                 key="frames")
            if f.shape != (h, w):
                raise InputError(f"frame {i}: size {f.shape} differs from frame 0 {(h, w)}", key="frames")
            return f

        frame(0)
        q = np.asarray(queries, dtype=np.float64).reshape(-1, 2)
        s, n = len(frames), len(q)
        xy = np.full((s, n, 2), np.nan)
        quality = np.zeros((s, n), np.float32)
        flags = np.zeros((s, n), np.uint8)
        inside = self._inside(q, w, h)
        xy[0, inside] = q[inside]
        quality[0, inside] = 1.0
        flags[:, ~inside] = FLAG_LOST
        if s == 1 or n == 0:
            return TrackResult(xy, quality, flags)

        half = o["template_half"]

        def prepare(t):
            """Pyramid (all ``levels``) of normalised frame t."""
            pyr = lucas_kanade.Pyramid(normalize_frame(frame(t), o["normalize"], o["norm_size"]))
            pyr.image(o["levels"])
            return pyr

        pyramids = _FramePyramids(prepare, s, background=o["prefetch"])
        opened.append(pyramids)
        get_pyr = pyramids.__getitem__

        def get_norm(t):
            return get_pyr(t).image(0)

        alive = inside.copy()                 # still worth searching for
        last_t = np.zeros(n, int)
        last_p = q.copy()
        vel = np.zeros((n, 2))                # own motion per frame, without the global shift
        shift = np.zeros((s, 2))              # global shift of each frame vs frame 0 (px)
        size = 2 * half + 1
        # frame 0's LK windows at the queries, sampled once per pyramid level (anchored
        # passes, recoveries from frame 0)
        frame0 = None
        if o["lk_backend"] != "opencv":
            frame0 = lucas_kanade.Templates(get_pyr(0), q, o["win"] // 2)
        tmpl0 = np.zeros((n, size, size), np.float32)
        if frame0 is not None and o["win"] // 2 == half:
            tmpl0[inside] = frame0.T[inside].reshape(-1, size, size)
        else:
            tmpl0[inside] = similarity.patches(get_norm(0), q[inside], half)
        # unit rows of the frame-0 and last-good templates (NCC = dot product)
        z0 = similarity.unit_rows(tmpl0.reshape(n, -1))
        zl = z0.copy()
        texture = tmpl0.reshape(n, -1).std(axis=1)   # contrast of each point's template
        misses = np.zeros(n, int)             # usable frames missed since the last observation
        nbr = coherence.neighbours(q, 2 * o["coherence_neighbours"], o["coherence_radius_px"])
        anchor_level = min(o["anchor_levels"], o["levels"])
        small0 = None                         # frame 0 at 1/4 resolution (camera jumps)

        # where the camera alone puts each query in each frame: motion + measured shift
        base = np.repeat(q[None], s, axis=0)
        if motion is not None:
            from ..stabilize import apply_homography

            motion = np.asarray(motion, np.float64)
            if motion.shape != (s, 3, 3):
                raise InputError(f"motion: expected shape {(s, 3, 3)}, got {motion.shape}", key="motion")
            base = np.stack([apply_homography(motion[t], q) for t in range(s)])
            base = np.where(np.isfinite(base), base, q[None])

        def camera_step(sel, t, r):
            """(m, 2) px the camera moved points sel from frames r (m,) to frame t."""
            return base[t, sel] + shift[t] - base[r, sel] - shift[r]

        def predict(sel, t):
            """Expected position (m, 2) in frame t of points sel from their last observation."""
            gap = (t - last_t[sel])[:, None]
            return last_p[sel] + camera_step(sel, t, last_t[sel]) + vel[sel] * gap

        def best_ncc(sel, patch, pick=None):
            """NCC of the patches patch[pick] (patch (M, h, w) or (M, h*w); pick (m,) int,
            default all) with the frame-0 / last-good templates of points sel (m,) -> (m,)
            the better one, and (c0, cl) for :func:`take`. The patches' unit rows go to
            unit_t[sel] (each point's row is that of its last evaluation in frame t: the one
            that accepted it, as an accepted point is not evaluated again)."""
            windows = np.ascontiguousarray(patch, np.float32).reshape(len(patch), size * size)
            pick = np.arange(len(sel)) if pick is None else pick
            c0, cl = similarity.ncc_two(windows, np.ascontiguousarray(pick, np.int64), z0, zl,
                                        np.ascontiguousarray(sel, np.int64), unit_t)
            return np.maximum(c0, cl), (c0, cl)

        def take(sel, pos, ncc):
            """Accept points sel at pos (m, 2) of frame t, keeping their NCCs (c0, cl) of
            ``best_ncc`` (and their unit rows, in unit_t) for the commit."""
            new_p[sel] = pos
            accepted[sel] = have_patch[sel] = True
            ncc0[sel], ncc_last[sel] = ncc[0], ncc[1]

        def part(ncc, keep):
            """The entries ``keep`` (mask or indices) of best_ncc's (c0, cl)."""
            return ncc[0][keep], ncc[1][keep]

        def lk_checked(sel, pyr_from, p_from, pred, far, level, min_ncc, templates=None):
            """LK of points sel (m,) from (pyr_from, p_from (m, 2) px) to frame t, starting
            at pred (m, 2), on ``level`` pyramid levels; kept when the point stayed inside,
            within far (m,) px of pred, its best NCC is >= min_ncc (the least its caller
            accepts: the costly backward LK is not run for points rejected anyway) and it
            passes the backward LK (all ``levels``, error <= fb_max_px) -> (rows r (k,) of
            sel kept, positions (k, 2), best NCC (k,), best_ncc's (c0, cl), failed (m,) bool:
            lost, left, jumped or failed the backward LK)."""
            p1, st, patch = self._lk(pyr_from, get_pyr(t), p_from, pred, level,
                                     templates=templates)
            r = np.flatnonzero(st & self._inside(p1, w, h)
                               & (np.linalg.norm(p1 - pred, axis=1) <= far))
            failed = np.ones(len(sel), bool)
            failed[r] = False
            if patch is None:
                c, nc = best_ncc(sel[r], similarity.patches(img_t, p1[r], half))
            else:
                c, nc = best_ncc(sel[r], patch, r)
            similar = c >= min_ncc
            r, c, nc = r[similar], c[similar], part(nc, similar)
            if len(r):
                pb, st2, _ = self._lk(get_pyr(t), pyr_from, p1[r], p_from[r], o["levels"],
                                      patches=False)
                fb = np.linalg.norm(pb - p_from[r], axis=1)
                back = st2 & (fb <= o["fb_max_px"])             # NaN error: not kept
                failed[r[~back]] = True
                r, c, nc = r[back], c[back], part(nc, back)
            return r, p1[r], c, nc, failed

        self.seconds = dict.fromkeys(("normalize", "anchored", "chained", "recovered",
                                      "redetected", "commit"), 0.0)
        clock = time.perf_counter()

        def lap(step):
            """Add the wall time since the last lap to ``self.seconds[step]``."""
            nonlocal clock
            now = time.perf_counter()
            self.seconds[step] += now - clock
            clock = now

        for t in range(1, s):
            idx_alive = np.flatnonzero(alive)
            new_p = np.full((n, 2), np.nan)
            accepted = np.zeros(n, bool)
            have_patch = np.zeros(n, bool)
            ncc0 = np.zeros(n)                # NCC with the frame-0 template
            ncc_last = np.zeros(n)            # ... with the last-good template
            fb_fail = np.zeros(n, bool)
            clock = time.perf_counter()
            img_t = get_norm(t)
            lap("normalize")
            unit_t = np.empty((n, size * size), np.float32)   # rows valid where have_patch
            count = dict.fromkeys(("n_anchored", "n_coherent", "n_chained", "n_recovered",
                                   "n_gap_recovered", "n_redetected"), 0)
            count["reacquired"] = count["searches_skipped"] = False
            shift[t] = shift[t - 1]           # the camera stays where it was, until measured
            # 1) points seen in frame t-1 or t-2: LK straight from frame 0, starting at the
            #    prediction (no drift accumulates over the batch). Accepted at once with a
            #    high NCC (frame-0 or last-good template) and a short jump; with a fair NCC
            #    when seen in t-1 and the step agrees with the accepted neighbours'.
            seen = idx_alive[last_t[idx_alive] == t - 1]
            first = idx_alive[last_t[idx_alive] >= t - 2]
            if len(first):
                gap = t - last_t[first]
                limit = o["anchor_jump_px"] + 0.5 * np.linalg.norm(vel[first], axis=1) * gap

                def first_pass():
                    """LK from frame 0 at the predictions -> (pred, ok, LK result, NCC) of
                    the points ``first``, NCC and positions of the ``ok`` ones only."""
                    pred = predict(first, t)
                    pa, st, patch = self._lk(get_pyr(0), get_pyr(t), q[first], pred, anchor_level,
                                             o["anchor_iterations"],
                                             None if frame0 is None else (frame0, first))
                    ok = st & self._inside(pa, w, h) & (np.linalg.norm(pa - pred, axis=1) <= limit)
                    if patch is None:
                        return (pred, ok, pa[ok]) + best_ncc(
                            first[ok], similarity.patches(img_t, pa[ok], half))
                    return (pred, ok, pa[ok]) + best_ncc(first[ok], patch, np.flatnonzero(ok))

                pred, ok, pc, c, nc = first_pass()
                if o["global_motion"] and (c >= o["anchor_ncc"]).sum() < o["reacquire_fraction"] * len(first):
                    # most points missed: an unexpected camera jump? Find it with the most
                    # textured points at coarse resolution, then try everyone again from there
                    if small0 is None:
                        small0 = quarter(get_norm(0))
                    jump = self._camera_jump(small0, img_t, q, first, pred, texture)
                    count["reacquired"] = jump is not None
                    if jump is not None:
                        shift[t] += jump
                        pred, ok, pc, c, nc = first_pass()
                cand, gap = first[ok], gap[ok]
                hi = c >= o["anchor_ncc"]
                sel = cand[hi]
                take(sel, pc[hi], part(nc, hi))
                if o["global_motion"] and len(sel) >= 20:
                    # the camera moved: the median residual of the confirmed points
                    shift[t] += np.median(pc[hi] - pred[ok][hi], axis=0)
                fair = ~hi & (c >= o["ncc_min"]) & (gap == 1)
                if fair.any() and len(sel) >= 10 and o["coherence_px"]:
                    doubt = cand[fair]
                    step = new_p - last_p
                    step[doubt] = pc[fair] - last_p[doubt]
                    good = self._coherent(nbr, doubt, accepted, step)
                    take(doubt[good], pc[fair][good], part(nc, np.flatnonzero(fair)[good]))
                    count["n_coherent"] = int(good.sum())
                count["n_anchored"] = len(sel)
            lap("anchored")
            # 2) the rest of them: LK from frame t-1 (appearance close to frame t),
            #    forward-backward checked, then NCC >= ncc_min or neighbour coherence
            rest = seen[~accepted[seen]]
            if len(rest):
                limit = o["search_px"] + 0.5 * np.linalg.norm(vel[rest], axis=1)
                least = min(o["ncc_min"], o["coherence_ncc_min"] if o["coherence_px"] else 1.0)
                r, pc, c, nc, failed = lk_checked(rest, get_pyr(t - 1), last_p[rest],
                                                  predict(rest, t), limit,
                                                  min(o["chain_levels"], o["levels"]), least)
                fb_fail[rest[failed]] = True
                cand = rest[r]
                if len(cand):
                    good = c >= o["ncc_min"]
                    take(cand[good], pc[good], part(nc, good))
                    count["n_chained"] = int(good.sum())
                    doubt = ~good & (c >= o["coherence_ncc_min"])
                    if doubt.any() and o["coherence_px"] and accepted.sum() >= 10:
                        step = new_p - last_p
                        step[cand[doubt]] = pc[doubt] - last_p[cand[doubt]]
                        more = np.zeros(len(cand), bool)
                        more[doubt] = self._coherent(nbr, cand[doubt], accepted, step)
                        take(cand[more], pc[more], part(nc, more))
                        count["n_coherent"] += int(more.sum())
            lap("chained")
            # a frame that stays below min_frame_fraction even if every point still searched
            # for were found is unusable (5): the searches below would be discarded
            pending = alive & ~accepted & (last_t < t - 1)
            hopeless = (len(idx_alive) >= 10 and accepted[idx_alive].sum() + pending.sum()
                        < o["min_frame_fraction"] * len(idx_alive))
            count["searches_skipped"] = bool(hopeless)
            # 3) points missing since an earlier frame (fog, occlusion): LK from frame 0
            #    on the whole pyramid at the prediction, forward-backward and NCC checked

            def recover(miss, pyr_from, p_from, far, templates=None):
                """LK of points miss from (pyr_from, p_from) to their predictions in frame
                t, checked (``lk_checked``, jump <= ``far`` px, NCC >= recover_ncc) -> how
                many were accepted. ``templates``: see :meth:`_lk`."""
                r, p1, c, nc, _ = lk_checked(miss, pyr_from, p_from, predict(miss, t), far,
                                             o["levels"], o["recover_ncc"], templates)
                good = c >= o["recover_ncc"]
                take(miss[r][good], p1[good], part(nc, good))
                return int(good.sum())

            miss = np.flatnonzero(alive & (misses <= o["recover_tries"]) & ~accepted
                                  & (last_t < t - 1))
            if len(miss) >= o["min_batch_points"] and not hopeless:
                far = o["search_px"] + 0.5 * np.linalg.norm(vel[miss], axis=1) * (t - last_t[miss])
                count["n_recovered"] = recover(miss, get_pyr(0), q[miss], far,
                                               None if frame0 is None else (frame0, miss))
            # 3b) missing in frame t-1 only, appearance changed since frame 0: LK from t-2
            miss = np.flatnonzero(alive & (misses <= 1) & ~accepted & (last_t == t - 2))
            if len(miss) >= o["min_batch_points"] and not hopeless:
                far = o["search_px"] + np.linalg.norm(vel[miss], axis=1)
                count["n_gap_recovered"] = recover(miss, get_pyr(t - 2), last_p[miss], far)
            lap("recovered")
            # 4) template re-detection (frame-0 and last-good templates) of points missing
            #    since an earlier frame, in a window around the prediction; by default only
            #    for points lost in unusable frames (``redetect_tries``): in a clear frame it
            #    rarely finds what the LK passes missed
            lost = np.flatnonzero(alive & (misses <= o["redetect_tries"]) & ~accepted & (last_t < t - 1))
            if len(lost) and not hopeless:
                lost = lost[np.argsort(t - last_t[lost], kind="stable")][:o["redetect_max"]]
                found, cand = self._redetect(lost, t, img_t, last_t, predict(lost, t), vel,
                                             tmpl0, zl.reshape(n, size, size), w, h)
                sel = lost[found]
                new_p[sel] = cand[found]
                accepted[sel] = True
                count["n_redetected"] = len(sel)
            lap("redetected")
            idx = np.flatnonzero(accepted)
            slow = idx[~have_patch[idx]]      # re-detected: no patch sampled yet
            if len(slow):
                patch = similarity.patches(img_t, new_p[slow], half)
                take(slow, new_p[slow], best_ncc(slow, patch)[1])
            # 5) a frame where too few points pass is unusable as a whole
            n_alive = max(len(idx_alive), 1)
            unstable = len(idx_alive) >= 10 and accepted[idx_alive].sum() < o["min_frame_fraction"] * n_alive
            self.stats.append({"frame": t, "n_alive": len(idx_alive), **count,
                               "n_accepted": int(accepted.sum()),
                               "shift_x": float(shift[t, 0]), "shift_y": float(shift[t, 1]),
                               "unstable": bool(unstable)})
            if unstable:
                accepted[:] = False
                flags[t] |= FLAG_UNSTABLE_FRAME
                shift[t] = shift[t - 1]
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
                vel[idx] = (new_p[idx] - last_p[idx] - camera_step(idx, t, r)) / gap[:, None]
                last_t[idx] = t
                last_p[idx] = new_p[idx]
                # the last-good template follows slow appearance change (moving, deforming
                # ground); patches of degraded frames (fog) correlate poorly and are not kept
                upd = idx[np.maximum(ncc0[idx], ncc_last[idx]) >= o["template_update_ncc"]]
                similarity.copy_rows(zl, upd, unit_t, upd)
            missed = alive & ~accepted
            flags[t, missed] |= FLAG_LOST   # provisional; cleared if interpolated later
            misses[accepted] = 0
            if not unstable:
                misses[missed] += 1
            if o["max_gap"] is not None:
                alive &= (t - last_t) <= o["max_gap"]
            pyramids.keep({0, t - 1, t})      # free the frames no longer referenced
            lap("commit")
            if progress is not None:
                progress(t, s - 1)
        # points given up (missing for more than max_gap frames) have no position from then
        # on: lost, like those still searched for
        flags[~np.isfinite(xy).all(axis=2)] |= FLAG_LOST
        return TrackResult(xy, quality, flags)

    def _camera_jump(self, small0, img_t, q, idx, pred, texture):
        """Global shift (2,) px to add to the predictions pred (m, 2) of points idx: template
        matching of the ``reacquire_points`` most textured of them at 1/4 resolution
        (small0: frame 0 at that resolution, :func:`~.brightness.quarter`; 9 x 9 coarse px
        templates, search +-``reacquire_px``); None unless at least 10 of them find a clear
        peak and agree within 1 coarse px."""
        import cv2

        o = self.options
        f = 4
        small_t = quarter(img_t)
        sh, sw = small0.shape
        r, rad = 4, int(np.ceil(o["reacquire_px"] / f))
        order = np.argsort(-texture[idx], kind="stable")[:o["reacquire_points"]]
        found = []
        for j in order:
            (x0, y0), (xp, yp) = np.rint((q[idx[j]] + 0.5) / f - 0.5).astype(int), \
                np.rint((pred[j] + 0.5) / f - 0.5).astype(int)
            if not (r <= x0 < sw - r and r <= y0 < sh - r):
                continue
            ya, yb, xa, xb = yp - r - rad, yp + r + rad + 1, xp - r - rad, xp + r + rad + 1
            if ya < 0 or xa < 0 or yb > sh or xb > sw:
                continue
            tmpl = small0[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1]
            res = cv2.matchTemplate(small_t[ya:yb, xa:xb], tmpl, cv2.TM_CCOEFF_NORMED)
            _, peak, _, (px, py) = cv2.minMaxLoc(res)
            if peak >= o["redetect_ncc"]:
                found.append((px - rad, py - rad))
        if len(found) < 10:
            return None
        d = np.asarray(found, float)
        jump = np.median(d, axis=0)
        if (np.abs(d - jump).max(axis=1) <= 1).sum() < 10:
            return None
        return jump * f

    def _coherent(self, nbr, doubt, ref, step):
        """Points ``doubt`` whose step (px) agrees with their accepted (``ref``) neighbours'
        (:func:`~.coherence.coherent`, ``coherence_px``, ``coherence_neighbours``)."""
        o = self.options
        return coherence.coherent(nbr, doubt, ref, step, k=o["coherence_neighbours"],
                                  tolerance_px=o["coherence_px"])

    def _redetect(self, idx, t, img_t, last_t, pred, vel, tmpl0, tmpl_last, w, h):
        """Template search in frame t for points idx around their predictions pred (n, 2)
        -> (found (n,) bool, positions (n, 2))."""
        import cv2

        o = self.options
        half = o["template_half"]
        n = len(idx)
        found = np.zeros(n, bool)
        cand = np.full((n, 2), np.nan)
        gaps = t - last_t[idx]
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
