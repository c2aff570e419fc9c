"""Classical default tracker: pyramidal Lucas-Kanade (``lucas_kanade.py``, OpenCV's algorithm)
anchored to frame 0, with forward-backward checks, neighbour coherence and re-detection
after fog.

Images are brightness-normalised once each (local mean/std: gain/offset changes do not
matter) and their pyramids built once, frame t+1's in a background thread while frame t is
tracked (``prefetch``, a :class:`~timelapse_velocity.frame_source.ReadAhead`); frame 0's LK
windows at the queries are sampled once per batch and pyramid level (anchored passes,
recoveries from frame 0). Predictions follow the camera (``motion`` from stabilisation, plus
each frame's residual global shift measured on the points confirmed first) and each point's
own motion.
Below, "t-1" and "t-2" are the last two usable frames before t: a frame found unusable (4)
is treated as absent, so the points seen before it are chained from there.
Per frame t, a cascade - one cheap pass settles most points, the checks run on the rest:
1. anchored pass, points seen in t-1 or t-2: LK from frame 0 at full resolution from the
   prediction; where the ground around a point has deformed since frame 0 (the affine
   motion of its ``strain_neighbours`` nearest neighbours to t-1 beyond ``strain_min``:
   ``strain.py``) with frame 0's window warped by that motion, elsewhere the square one;
   accepted with NCC >= ``anchor_ncc`` against the frame-0 (warped) or last-good
   template and a short jump, or (seen in t-1) with NCC >= ``ncc_min`` when the step
   agrees with the median step of the nearest accepted neighbours (``coherence_px``).
   When fewer than ``reacquire_fraction`` pass, a camera jump is searched for by template
   matching at 1/4 resolution and the pass repeated;
2. chained pass, the rest seen in t-1: LK t-1 -> t, NCC >= ``ncc_min`` (``recover_ncc``
   when unusable frames lie between t-1 and t) or neighbour coherence (NCC >=
   ``coherence_ncc_min``: snow dusting, shadows), and - only for points that pass the
   NCC - forward-backward error <= ``fb_max_px`` (else FLAG_FB_FAIL);
3. recoveries of points not observed in the frame just before t (missing, or last seen
   before an unusable frame): LK from frame 0 on the whole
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
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import InputError, TrackingError
from ..frame_source import ReadAhead
from ..stabilize import apply_homography
from . import coherence, lucas_kanade, similarity, strain
from .base import (
    FLAG_FB_FAIL,
    FLAG_INTERPOLATED,
    FLAG_LOST,
    FLAG_UNSTABLE_FRAME,
    Frames,
    Motion,
    Progress,
    Queries,
    TrackResult,
)
from .brightness import normalize_frame, quarter
from .klt_options import DEFAULT_OPTIONS, KLTOptions

__all__ = ["DEFAULT_OPTIONS", "KLTOptions", "KLTTracker"]

#: the steps of a frame whose wall time is in ``TrackResult.seconds``
STEPS = ("normalize", "anchored", "chained", "recovered", "redetected", "commit")
#: the per-frame counters of ``TrackResult.stats`` reset in every frame
COUNTERS = (
    "n_anchored",
    "n_coherent",
    "n_chained",
    "n_recovered",
    "n_gap_recovered",
    "n_redetected",
)


def _subpixel_peak(res: np.ndarray) -> tuple[float, float, float]:
    """Location (x, y) and value of the maximum of a correlation map, parabola-refined."""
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


def _inside(p: np.ndarray, w: int, h: int) -> np.ndarray:
    """(m,) bool: positions p (m, 2) px finite and inside a w x h image."""
    return (
        np.isfinite(p).all(axis=1)
        & (p[:, 0] >= 0)
        & (p[:, 0] <= w - 1)
        & (p[:, 1] >= 0)
        & (p[:, 1] <= h - 1)
    )


def _part(ncc: tuple, keep) -> tuple:
    """The entries ``keep`` (mask or indices) of :meth:`_Batch.best_ncc`'s (c0, cl)."""
    return ncc[0][keep], ncc[1][keep]


class KLTTracker:
    """Pyramidal Lucas-Kanade tracker with re-detection.

    ``KLTTracker(KLTOptions(...))``, ``KLTTracker(win=25, ...)`` (the keyword options of
    :class:`~.klt_options.KLTOptions`, as ``make_tracker("klt", **options)`` passes them) or
    both (the keywords change the given options)."""

    #: changes whenever results change for the same inputs (cached batches are recomputed)
    version = "7"
    #: one tracker may run several batches at once in threads (each track() call keeps its
    #: own state, a :class:`_Batch`; the kernels release the GIL): the track stage's
    #: ``[compute] threads``
    thread_safe = True

    def __init__(self, options: KLTOptions | None = None, /, **overrides):
        if options is None:
            options = KLTOptions.from_options(overrides)
        elif not isinstance(options, KLTOptions):
            raise InputError(
                f"KLTTracker: expected KLTOptions, got {type(options).__name__}", key="tracking"
            )
        elif overrides:
            options = options.replace(**overrides)
        self.options: KLTOptions = options

    @property
    def match_window(self) -> int:
        """The LK window (px): ``quality`` is the NCC of such windows (tracking.precision)."""
        return int(self.options.win)

    @property
    def match_normalization(self) -> tuple[str, int]:
        """(mode, box px) of the brightness normalisation of the matched windows."""
        return self.options.normalize, int(self.options.norm_size)

    def __getstate__(self):
        # picklable for process pools / Dask: the thread pool is recreated on demand
        state = dict(self.__dict__)
        state.pop("_executor", None)
        return state

    def _pool(self):
        if getattr(self, "_executor", None) is None:
            self._executor = ThreadPoolExecutor(max_workers=max(1, int(self.options.threads)))
        return self._executor

    def _lk(
        self,
        pyr0,
        pyr1,
        p0,
        p1_guess,
        max_level=None,
        iterations=None,
        templates=None,
        patches=True,
        out=None,
    ):
        """LK p0 -> p1 (n, 2) px from the guess (pyr0/pyr1: :class:`~.lucas_kanade.Pyramid`
        of the normalised frames) -> (p1, status (n,), patches (n, 2T+1, 2T+1) float32 of
        pyr1 at p1, or None when the window is not the template size or ``patches`` is
        False). ``templates``:
        (:class:`~.lucas_kanade.Templates` of pyr0, rows) - pyr0's windows at p0 = their
        points[rows], sampled before (on any level); ``out`` then takes the patches
        (C-contiguous float32 (n, (2T+1)^2), the template size only).
        Large calls are split over ``threads`` threads (the kernels release the GIL; every
        point is tracked independently, so the result is identical to one call)."""
        o = self.options
        level = o.levels if max_level is None else max_level
        iters = o.lk_iterations if iterations is None else iterations
        a = np.ascontiguousarray(p0, np.float64).reshape(-1, 2)
        b = np.ascontiguousarray(p1_guess, np.float64).reshape(-1, 2)
        half = o.win // 2
        shaped = half == o.template_half

        if o.lk_backend == "opencv":

            def run(sl):
                return lucas_kanade.track_opencv(
                    pyr0,
                    pyr1,
                    a[sl],
                    b[sl],
                    win=o.win,
                    max_level=level,
                    iterations=iters,
                    eps=o.lk_eps_px,
                )
        elif templates is not None:
            tm, rows = templates

            def run(sl):
                return tm.track(
                    rows[sl],
                    pyr1,
                    b[sl],
                    iterations=iters,
                    eps=o.lk_eps_px,
                    max_level=level,
                    patches=patches,
                    out=None if out is None else out[sl],
                )
        else:

            def run(sl):
                return lucas_kanade.track(
                    pyr0,
                    pyr1,
                    a[sl],
                    b[sl],
                    half=half,
                    max_level=level,
                    iterations=iters,
                    eps=o.lk_eps_px,
                    patches=patches,
                )

        k = max(1, int(o.threads))
        n = len(a)
        if k > 1 and n >= o.thread_min_points:
            bounds = np.linspace(0, n, k + 1).astype(int)
            parts = list(self._pool().map(run, [slice(bounds[i], bounds[i + 1]) for i in range(k)]))
        else:
            parts = [run(slice(0, n))]
        if len(parts) == 1:
            p1, st, patch = parts[0]
        else:
            p1 = np.concatenate([x[0] for x in parts])
            st = np.concatenate([x[1] for x in parts])
            if out is not None and patches:
                patch = out
            else:
                patch = None if parts[0][2] is None else np.concatenate([x[2] for x in parts])
        if not shaped or patch is None:
            return p1, st, None
        size = 2 * half + 1
        return p1, st, patch.reshape(n, size, size)

    def track(
        self, frames: Frames, queries: Queries, *, progress: Progress = None, motion: Motion = None
    ) -> TrackResult:
        """Track queries (N, 2) px of frame 0 through frames (a sequence of S (H, W) uint8
        images, read in order as needed) -> TrackResult.

        ``motion``: optional (S, 3, 3) homographies frame-0 px -> frame-t px, the camera's
        motion as far as known (e.g. from stabilisation); predictions follow it, so camera
        jumps beyond the LK capture range do not lose the points.

        The result's ``stats`` holds the per-frame counters of the run (list of dicts, one
        per frame 1..S-1), its ``seconds`` the wall time of each step of the frame loop
        (``STEPS``). Each call keeps its own state: calls may run at once in threads.
        """
        batch = _Batch(self, frames, queries, motion)
        try:
            return batch.run(progress)
        finally:
            batch.close()  # no thread left, also on errors


@dataclass
class _Frame:
    """What the cascade knows about frame t while it runs (n points of the batch)."""

    t: int
    prev: int  # the last usable frame before t (t-1 unless unusable)
    prev2: int  # the usable frame before that (-1: none)
    img: np.ndarray  # normalised frame t, (H, W) uint8
    idx_alive: np.ndarray  # (m,) points still searched for at the start of frame t
    new_p: np.ndarray  # (n, 2) px accepted positions (NaN elsewhere)
    accepted: np.ndarray  # (n,) bool
    have_patch: np.ndarray  # (n,) bool: unit_t row and NCCs of the accepted position
    ncc0: np.ndarray  # (n,) NCC with the frame-0 template
    ncc_last: np.ndarray  # (n,) ... with the last-good template
    fb_fail: np.ndarray  # (n,) bool: failed the chained pass's checks
    unit_t: np.ndarray  # (n, size^2) float32 unit rows of frame t's patches
    count: dict = field(default_factory=dict)  # this frame's row of TrackResult.stats

    @classmethod
    def start(cls, t: int, usable: list, img: np.ndarray, alive: np.ndarray, size: int) -> _Frame:
        """Frame t's empty state; usable: the usable frames before t, in order."""
        n = len(alive)
        count = dict.fromkeys(COUNTERS, 0)
        count["reacquired"] = count["searches_skipped"] = False
        return cls(
            t=t,
            prev=usable[-1],
            prev2=usable[-2] if len(usable) > 1 else -1,
            img=img,
            idx_alive=np.flatnonzero(alive),
            new_p=np.full((n, 2), np.nan),
            accepted=np.zeros(n, bool),
            have_patch=np.zeros(n, bool),
            ncc0=np.zeros(n),
            ncc_last=np.zeros(n),
            fb_fail=np.zeros(n, bool),
            unit_t=np.empty((n, size * size), np.float32),  # rows valid where have_patch
            count=count,
        )


class _Batch:
    """One ``track()`` call: the batch's frames, queries and per-point state, the cascade's
    passes as methods taking the frame's :class:`_Frame`.

    Per point (n,): ``alive`` (still searched for), ``last_t`` / ``last_p`` (last frame and
    position observed), ``vel`` (own motion per frame, px, without the camera's),
    ``misses`` (usable frames missed since the last observation), the frame-0 and last-good
    templates' unit rows ``z0`` / ``zl``; per frame (S,): ``shift`` (global shift vs frame 0,
    px); ``base`` (S, n, 2): where the camera alone puts each query (``motion``)."""

    def __init__(self, tracker: KLTTracker, frames, queries, motion):
        o = self.o = tracker.options
        self.lk = tracker._lk
        self.pyramids = None
        self.stats: list[dict] = []
        self.seconds = dict.fromkeys(STEPS, 0.0)
        if len(frames) < 1:
            raise TrackingError("no frames to track")
        # frames are read when first needed (a lazily decoding sequence overlaps decoding
        # with tracking) and checked then
        self.frames = frames
        self.first = np.asarray(frames[0])
        self.h, self.w = self.first.shape[:2]
        self.frame(0)
        q = self.q = np.asarray(queries, dtype=np.float64).reshape(-1, 2)
        s, n = self.s, self.n = len(frames), len(q)
        self.xy = np.full((s, n, 2), np.nan)
        self.quality = np.zeros((s, n), np.float32)
        self.flags = np.zeros((s, n), np.uint8)
        inside = _inside(q, self.w, self.h)
        self.xy[0, inside] = q[inside]
        self.quality[0, inside] = 1.0
        self.flags[:, ~inside] = FLAG_LOST
        self.done = s == 1 or n == 0
        if self.done:
            return
        half = self.half = o.template_half
        size = self.size = 2 * half + 1
        self.pyramids = ReadAhead(self.prepare, s, ahead=1, background=o.prefetch, name="prepare")
        self.alive = inside.copy()
        self.last_t = np.zeros(n, int)
        self.last_p = q.copy()
        self.vel = np.zeros((n, 2))
        self.shift = np.zeros((s, 2))
        self.usable = [0]  # frames not flagged unusable so far
        # frame 0's LK windows at the queries, sampled once per pyramid level (anchored
        # passes, recoveries from frame 0)
        self.frame0 = None
        if o.lk_backend != "opencv":
            self.frame0 = lucas_kanade.Templates(self.pyr(0), q, o.win // 2)
        tmpl0 = self.tmpl0 = np.zeros((n, size, size), np.float32)
        if self.frame0 is not None and o.win // 2 == half:
            tmpl0[inside] = self.frame0.T[inside].reshape(-1, size, size)
        else:
            tmpl0[inside] = similarity.patches(self.norm(0), q[inside], half)
        # unit rows of the frame-0 and last-good templates (NCC = dot product)
        self.z0 = similarity.unit_rows(tmpl0.reshape(n, -1))
        self.zl = self.z0.copy()
        self.texture = tmpl0.reshape(n, -1).std(axis=1)  # contrast of each point's template
        self.misses = np.zeros(n, int)
        self.nbr = coherence.neighbours(q, 2 * o.coherence_neighbours, o.coherence_radius_px)
        self.anchor_level = min(o.anchor_levels, o.levels)
        self.small0 = None  # frame 0 at 1/4 resolution
        self.base = np.repeat(q[None], s, axis=0)
        if motion is not None:
            motion = np.asarray(motion, np.float64)
            if motion.shape != (s, 3, 3):
                raise InputError(
                    f"motion: expected shape {(s, 3, 3)}, got {motion.shape}", key="motion"
                )
            base = np.stack([apply_homography(motion[t], q) for t in range(s)])
            self.base = np.where(np.isfinite(base), base, q[None])
        self.clock = time.perf_counter()

    # -- frames ----------------------------------------------------------------------------
    def frame(self, i: int) -> np.ndarray:
        """Frame i, checked: (H, W) uint8 of frame 0's size."""
        f = self.first if i == 0 else np.asarray(self.frames[i])
        if f.ndim != 2 or f.dtype != np.uint8:
            raise InputError(
                f"frame {i}: expected (H, W) uint8 grey, got {f.shape} {f.dtype}", key="frames"
            )
        if f.shape != (self.h, self.w):
            raise InputError(
                f"frame {i}: size {f.shape} differs from frame 0 {(self.h, self.w)}", key="frames"
            )
        return f

    def prepare(self, t: int) -> lucas_kanade.Pyramid:
        """Pyramid (all ``levels``) of normalised frame t."""
        pyr = lucas_kanade.Pyramid(
            normalize_frame(self.frame(t), self.o.normalize, self.o.norm_size)
        )
        pyr.image(self.o.levels)
        return pyr

    def pyr(self, t: int) -> lucas_kanade.Pyramid:
        return self.pyramids[t]

    def norm(self, t: int) -> np.ndarray:
        """Normalised frame t, (H, W) uint8."""
        return self.pyr(t).image(0)

    def close(self) -> None:
        if self.pyramids is not None:
            self.pyramids.close()

    def lap(self, step: str) -> None:
        """Add the wall time since the last lap to ``seconds[step]``."""
        now = time.perf_counter()
        self.seconds[step] += now - self.clock
        self.clock = now

    # -- prediction and similarity ---------------------------------------------------------
    def camera_step(self, sel, t, r):
        """(m, 2) px the camera moved points sel from frames r (m,) to frame t."""
        return self.base[t, sel] + self.shift[t] - self.base[r, sel] - self.shift[r]

    def predict(self, sel, t):
        """Expected position (m, 2) in frame t of points sel from their last observation."""
        gap = (t - self.last_t[sel])[:, None]
        return self.last_p[sel] + self.camera_step(sel, t, self.last_t[sel]) + self.vel[sel] * gap

    def best_ncc(self, f: _Frame, sel, patch, pick=None):
        """NCC of the patches patch[pick] (patch (M, h, w) or (M, h*w); pick (m,) int,
        default all) with the frame-0 / last-good templates of points sel (m,) -> (m,)
        the better one, and (c0, cl) for :meth:`take`. The patches' unit rows go to
        f.unit_t[sel] (each point's row is that of its last evaluation in frame t: the one
        that accepted it, as an accepted point is not evaluated again)."""
        size = self.size
        windows = np.ascontiguousarray(patch, np.float32).reshape(len(patch), size * size)
        pick = np.arange(len(sel)) if pick is None else pick
        c0, cl = similarity.ncc_two(
            windows,
            np.ascontiguousarray(pick, np.int64),
            self.z0,
            self.zl,
            np.ascontiguousarray(sel, np.int64),
            f.unit_t,
        )
        return np.maximum(c0, cl), (c0, cl)

    @staticmethod
    def take(f: _Frame, sel, pos, ncc):
        """Accept points sel at pos (m, 2) of frame t, keeping their NCCs (c0, cl) of
        :meth:`best_ncc` (and their unit rows, in f.unit_t) for the commit."""
        f.new_p[sel] = pos
        f.accepted[sel] = f.have_patch[sel] = True
        f.ncc0[sel], f.ncc_last[sel] = ncc[0], ncc[1]

    def coherent(self, doubt, ref, step):
        """Points ``doubt`` whose step (px) agrees with their accepted (``ref``) neighbours'
        (:func:`~.coherence.coherent`, ``coherence_px``, ``coherence_neighbours``)."""
        return coherence.coherent(
            self.nbr,
            doubt,
            ref,
            step,
            k=self.o.coherence_neighbours,
            tolerance_px=self.o.coherence_px,
        )

    def lk_checked(
        self, f: _Frame, sel, pyr_from, p_from, pred, far, level, min_ncc, templates=None
    ):
        """LK of points sel (m,) from (pyr_from, p_from (m, 2) px) to frame t, starting
        at pred (m, 2), on ``level`` pyramid levels; kept when the point stayed inside,
        within far (m,) px of pred, its best NCC is >= min_ncc (the least its caller
        accepts: the costly backward LK is not run for points rejected anyway) and it
        passes the backward LK (all ``levels``, error <= fb_max_px) -> (rows r (k,) of
        sel kept, positions (k, 2), best NCC (k,), best_ncc's (c0, cl), failed (m,) bool:
        lost, left, jumped or failed the backward LK)."""
        p1, st, patch = self.lk(pyr_from, self.pyr(f.t), p_from, pred, level, templates=templates)
        r = np.flatnonzero(
            st & _inside(p1, self.w, self.h) & (np.linalg.norm(p1 - pred, axis=1) <= far)
        )
        failed = np.ones(len(sel), bool)
        failed[r] = False
        if patch is None:
            c, nc = self.best_ncc(f, sel[r], similarity.patches(f.img, p1[r], self.half))
        else:
            c, nc = self.best_ncc(f, sel[r], patch, r)
        similar = c >= min_ncc
        r, c, nc = r[similar], c[similar], _part(nc, similar)
        if len(r):
            pb, st2, _ = self.lk(
                self.pyr(f.t), pyr_from, p1[r], p_from[r], self.o.levels, patches=False
            )
            fb = np.linalg.norm(pb - p_from[r], axis=1)
            back = st2 & (fb <= self.o.fb_max_px)  # NaN error: not kept
            failed[r[~back]] = True
            r, c, nc = r[back], c[back], _part(nc, back)
        return r, p1[r], c, nc, failed

    # -- the frame loop --------------------------------------------------------------------
    def run(self, progress) -> TrackResult:
        if not self.done:
            for t in range(1, self.s):
                self.track_frame(t)
                if progress is not None:
                    progress(t, self.s - 1)
            # points given up (missing for more than max_gap frames) have no position from
            # then on: lost, like those still searched for
            self.flags[~np.isfinite(self.xy).all(axis=2)] |= FLAG_LOST
        return TrackResult(
            self.xy, self.quality, self.flags, stats=self.stats, seconds=self.seconds
        )

    def track_frame(self, t: int) -> None:
        """The cascade for frame t (``klt.py``'s docstring), committed to the batch state."""
        alive = self.alive
        self.clock = time.perf_counter()
        f = _Frame.start(t, self.usable, self.norm(t), alive, self.size)
        self.lap("normalize")
        self.shift[t] = self.shift[t - 1]  # the camera stays where it was, until measured
        self.anchored_pass(f)
        self.lap("anchored")
        self.chained_pass(f)
        self.lap("chained")
        # a frame that stays below min_frame_fraction even if every point still searched
        # for were found is unusable (5): the searches below would be discarded
        pending = alive & ~f.accepted & (self.last_t < t - 1)
        hopeless = len(f.idx_alive) >= 10 and f.accepted[
            f.idx_alive
        ].sum() + pending.sum() < self.o.min_frame_fraction * len(f.idx_alive)
        f.count["searches_skipped"] = bool(hopeless)
        if not hopeless:
            self.recoveries(f)
        self.lap("recovered")
        if not hopeless:
            self.redetection(f)
        self.lap("redetected")
        self.commit(f)
        self.lap("commit")

    def anchored_pass(self, f: _Frame) -> None:
        """1) points seen in frame t-1 or t-2 (f.prev, f.prev2): LK straight from frame 0, starting
        at the
        prediction (no drift accumulates over the batch). Accepted at once with a high NCC
        (frame-0 or last-good template) and a short jump; with a fair NCC when seen in t-1
        and the step agrees with the accepted neighbours'. Too few accepted: a camera jump
        is searched for and the pass repeated."""
        o, t, idx_alive = self.o, f.t, f.idx_alive
        first = idx_alive[self.last_t[idx_alive] >= f.prev2]
        if not len(first):
            return
        first, warp = self.deformed_windows(f, first)
        gap = t - self.last_t[first]
        limit = o.anchor_jump_px + 0.5 * np.linalg.norm(self.vel[first], axis=1) * gap

        def attempt():
            """LK from frame 0 at the predictions -> (pred, ok, LK result, NCC) of the
            points ``first``, NCC and positions of the ``ok`` ones only."""
            pred = self.predict(first, t)
            pa, st, patch = self.anchored_lk(t, first, pred, warp)
            ok = st & _inside(pa, self.w, self.h) & (np.linalg.norm(pa - pred, axis=1) <= limit)
            if patch is None:
                c, nc = self.best_ncc(f, first[ok], similarity.patches(f.img, pa[ok], self.half))
            else:
                c, nc = self.best_ncc(f, first[ok], patch, np.flatnonzero(ok))
            if warp is not None:
                c, nc = self.deformed_ncc(f, first, ok, warp, nc)
            return pred, ok, pa[ok], c, nc

        pred, ok, pc, c, nc = attempt()
        if o.global_motion and (c >= o.anchor_ncc).sum() < o.reacquire_fraction * len(first):
            # most points missed: an unexpected camera jump? Find it with the most textured
            # points at coarse resolution, then try everyone again from there
            if self.small0 is None:
                self.small0 = quarter(self.norm(0))
            jump = self.camera_jump(f.img, first, pred)
            f.count["reacquired"] = jump is not None
            if jump is not None:
                self.shift[t] += jump
                pred, ok, pc, c, nc = attempt()
        cand = first[ok]
        hi = c >= o.anchor_ncc
        sel = cand[hi]
        self.take(f, sel, pc[hi], _part(nc, hi))
        if o.global_motion and len(sel) >= 20:
            # the camera moved: the median residual of the confirmed points
            self.shift[t] += np.median(pc[hi] - pred[ok][hi], axis=0)
        fair = ~hi & (c >= o.ncc_min) & (self.last_t[cand] == f.prev)
        if fair.any() and len(sel) >= 10 and o.coherence_px:
            doubt = cand[fair]
            step = f.new_p - self.last_p
            step[doubt] = pc[fair] - self.last_p[doubt]
            good = self.coherent(doubt, f.accepted, step)
            self.take(f, doubt[good], pc[fair][good], _part(nc, np.flatnonzero(fair)[good]))
            f.count["n_coherent"] = int(good.sum())
        f.count["n_anchored"] = len(sel)

    def deformed_windows(self, f: _Frame, first):
        """Points among ``first`` (m,) whose neighbourhood has deformed since frame 0 (the
        local affine motion to the last usable frame, :func:`~.strain.local_jacobians`,
        beyond ``strain_min``) -> (first reordered: the others, then those k points; None
        or (their frame-0 windows warped by that motion, a
        :class:`~.lucas_kanade.WarpedTemplates`, and those windows' unit rows (k, size^2)
        for the NCC, None unless the LK window is the template's size))."""
        o = self.o
        if not o.strain_neighbours or self.frame0 is None or f.prev == 0:
            return first, None
        seen = self.last_t == f.prev
        J, fitted = strain.local_jacobians(
            self.q, self.last_p, self.nbr, seen, first, k=o.strain_neighbours
        )
        deformed = fitted & (np.abs(J - np.eye(2)).max(axis=(1, 2)) > o.strain_min)
        deformed[deformed] = np.linalg.det(J[deformed]) > 0.25  # folded fits: square windows
        if not deformed.any():
            return first, None
        tm = lucas_kanade.WarpedTemplates(
            self.pyr(0), self.q[first[deformed]], np.linalg.inv(J[deformed]), o.win // 2
        )
        zw = similarity.unit_rows(np.ascontiguousarray(tm.T)) if o.win // 2 == self.half else None
        return np.concatenate([first[~deformed], first[deformed]]), (tm, zw)

    def deformed_ncc(self, f: _Frame, first, ok, warp, nc):
        """The anchored pass's NCCs (c0, cl) of points first[ok] (``best_ncc``) with c0 of
        the deformed points (the last ones of first, ``warp``) taken against their deformed
        frame-0 window -> (best NCC, (c0, cl))."""
        _, zw = warp
        if zw is None:
            return np.maximum(*nc), nc
        okr = np.flatnonzero(ok)
        sub = np.flatnonzero(okr >= len(first) - len(zw))
        c0 = np.array(nc[0], copy=True)
        c0[sub] = np.einsum(
            "ij,ij->i", f.unit_t[first[okr[sub]]], zw[okr[sub] - (len(first) - len(zw))]
        )
        return np.maximum(c0, nc[1]), (c0, nc[1])

    def anchored_lk(self, t, first, pred, warp):
        """LK of points first (m,) from frame 0 to their predictions pred (m, 2) in frame t,
        the last ones with the deformed windows of ``warp`` (:meth:`deformed_windows`) ->
        (positions (m, 2), status (m,), frame-t patches (m, size, size) or None)."""
        o = self.o

        def lk(part, templates, out=None):
            return self.lk(
                self.pyr(0),
                self.pyr(t),
                self.q[first[part]],
                pred[part],
                self.anchor_level,
                o.anchor_iterations,
                templates,
                out=out,
            )

        if warp is None:
            return lk(slice(None), None if self.frame0 is None else (self.frame0, first))
        tm, _ = warp
        m, k = len(first), len(tm.pts)
        square, deformed = slice(0, m - k), slice(m - k, m)
        size = 2 * (o.win // 2) + 1
        patch = np.zeros((m, size * size), np.float32)
        p_sq, st_sq, patch_sq = lk(square, (self.frame0, first[square]), patch[square])
        p_w, st_w, _ = lk(deformed, (tm, np.arange(k)), patch[deformed])
        pa, st = np.concatenate([p_sq, p_w]), np.concatenate([st_sq, st_w])
        return pa, st, None if patch_sq is None else patch.reshape(m, size, size)

    def chained_pass(self, f: _Frame) -> None:
        """2) the rest of the points seen in t-1 (f.prev, the last usable frame): LK from
        there (appearance close to frame t), forward-backward checked, then NCC >= ncc_min
        (recover_ncc when unusable frames lie between) or neighbour coherence."""
        o, t, idx_alive = self.o, f.t, f.idx_alive
        seen = idx_alive[self.last_t[idx_alive] == f.prev]
        rest = seen[~f.accepted[seen]]
        if not len(rest):
            return
        limit = o.search_px + 0.5 * np.linalg.norm(self.vel[rest], axis=1)
        least = min(o.ncc_min, o.coherence_ncc_min if o.coherence_px else 1.0)
        r, pc, c, nc, failed = self.lk_checked(
            f,
            rest,
            self.pyr(f.prev),
            self.last_p[rest],
            self.predict(rest, t),
            limit,
            min(o.chain_levels, o.levels),
            least,
        )
        f.fb_fail[rest[failed]] = True
        cand = rest[r]
        if not len(cand):
            return
        # across unusable frames the NCC the recoveries ask for (or neighbour coherence)
        good = c >= (o.ncc_min if f.prev == t - 1 else max(o.ncc_min, o.recover_ncc))
        self.take(f, cand[good], pc[good], _part(nc, good))
        f.count["n_chained"] = int(good.sum())
        doubt = ~good & (c >= o.coherence_ncc_min)
        if doubt.any() and o.coherence_px and f.accepted.sum() >= 10:
            step = f.new_p - self.last_p
            step[cand[doubt]] = pc[doubt] - self.last_p[cand[doubt]]
            more = np.zeros(len(cand), bool)
            more[doubt] = self.coherent(cand[doubt], f.accepted, step)
            self.take(f, cand[more], pc[more], _part(nc, more))
            f.count["n_coherent"] += int(more.sum())

    def recover(self, f: _Frame, miss, pyr_from, p_from, far, templates=None) -> int:
        """LK of points miss from (pyr_from, p_from) to their predictions in frame t,
        checked (:meth:`lk_checked`, jump <= ``far`` px, NCC >= recover_ncc) -> how many
        were accepted. ``templates``: see :meth:`KLTTracker._lk`."""
        o = self.o
        r, p1, c, nc, _ = self.lk_checked(
            f,
            miss,
            pyr_from,
            p_from,
            self.predict(miss, f.t),
            far,
            o.levels,
            o.recover_ncc,
            templates,
        )
        good = c >= o.recover_ncc
        self.take(f, miss[r][good], p1[good], _part(nc, good))
        return int(good.sum())

    def recoveries(self, f: _Frame) -> None:
        """3) points missing since an earlier frame (fog, occlusion): LK from frame 0 on
        the whole pyramid at the prediction; 3b) missing in frame t-1 only, appearance
        changed since frame 0: LK from t-2 (f.prev2); both forward-backward and NCC checked."""
        o, t, alive, last_t, vel = self.o, f.t, self.alive, self.last_t, self.vel
        miss = np.flatnonzero(
            alive & (self.misses <= o.recover_tries) & ~f.accepted & (last_t < t - 1)
        )
        if len(miss) >= o.min_batch_points:
            far = o.search_px + 0.5 * np.linalg.norm(vel[miss], axis=1) * (t - last_t[miss])
            f.count["n_recovered"] = self.recover(
                f,
                miss,
                self.pyr(0),
                self.q[miss],
                far,
                None if self.frame0 is None else (self.frame0, miss),
            )
        miss = np.flatnonzero(alive & (self.misses <= 1) & ~f.accepted & (last_t == f.prev2))
        if len(miss) >= o.min_batch_points:
            far = o.search_px + np.linalg.norm(vel[miss], axis=1)
            f.count["n_gap_recovered"] = self.recover(
                f, miss, self.pyr(f.prev2), self.last_p[miss], far
            )

    def redetection(self, f: _Frame) -> None:
        """4) template re-detection (frame-0 and last-good templates) of points missing
        since an earlier frame, in a window around the prediction; by default only for
        points lost in unusable frames (``redetect_tries``): in a clear frame it rarely
        finds what the LK passes missed."""
        o, t = self.o, f.t
        lost = np.flatnonzero(
            self.alive & (self.misses <= o.redetect_tries) & ~f.accepted & (self.last_t < t - 1)
        )
        if not len(lost):
            return
        lost = lost[np.argsort(t - self.last_t[lost], kind="stable")][: o.redetect_max]
        found, cand = self.redetect(f, lost, self.predict(lost, t))
        sel = lost[found]
        f.new_p[sel] = cand[found]
        f.accepted[sel] = True
        f.count["n_redetected"] = len(sel)

    def commit(self, f: _Frame) -> None:
        """5) a frame where too few points pass is unusable as a whole; 6) commit the
        accepted points, interpolate the frames they missed, update motion and templates."""
        o, t, accepted, idx_alive = self.o, f.t, f.accepted, f.idx_alive
        xy, flags, last_t, last_p = self.xy, self.flags, self.last_t, self.last_p
        idx = np.flatnonzero(accepted)
        slow = idx[~f.have_patch[idx]]  # re-detected: no patch sampled yet
        if len(slow):
            patch = similarity.patches(f.img, f.new_p[slow], self.half)
            self.take(f, slow, f.new_p[slow], self.best_ncc(f, slow, patch)[1])
        n_alive = max(len(idx_alive), 1)
        unstable = (
            len(idx_alive) >= 10 and accepted[idx_alive].sum() < o.min_frame_fraction * n_alive
        )
        self.stats.append(
            {
                "frame": t,
                "n_alive": len(idx_alive),
                **f.count,
                "n_accepted": int(accepted.sum()),
                "shift_x": float(self.shift[t, 0]),
                "shift_y": float(self.shift[t, 1]),
                "unstable": bool(unstable),
            }
        )
        if unstable:
            accepted[:] = False
            flags[t] |= FLAG_UNSTABLE_FRAME
            self.shift[t] = self.shift[t - 1]
        flags[t, f.fb_fail] |= FLAG_FB_FAIL
        idx = np.flatnonzero(accepted)
        if len(idx):
            r = last_t[idx]
            new_p = f.new_p
            xy[t, idx] = new_p[idx]
            self.quality[t, idx] = np.clip(f.ncc0[idx], 0, 1)
            gap = t - r
            for g in np.unique(gap[gap > 1]):
                sel = idx[gap == g]
                r0 = t - g
                for k in range(1, g):
                    a = k / g
                    xy[r0 + k, sel] = (1 - a) * last_p[sel] + a * new_p[sel]
                    flags[r0 + k, sel] |= FLAG_INTERPOLATED
                    flags[r0 + k, sel] &= np.uint8(~FLAG_LOST & 0xFF)
            self.vel[idx] = (new_p[idx] - last_p[idx] - self.camera_step(idx, t, r)) / gap[:, None]
            last_t[idx] = t
            last_p[idx] = new_p[idx]
            # the last-good template follows slow appearance change (moving, deforming
            # ground); patches of degraded frames (fog) correlate poorly and are not kept
            upd = idx[np.maximum(f.ncc0[idx], f.ncc_last[idx]) >= o.template_update_ncc]
            similarity.copy_rows(self.zl, upd, f.unit_t, upd)
        missed = self.alive & ~accepted
        flags[t, missed] |= FLAG_LOST  # provisional; cleared if interpolated later
        self.misses[accepted] = 0
        if not unstable:
            self.misses[missed] += 1
        if o.max_gap is not None:
            self.alive &= (t - last_t) <= o.max_gap
        if not unstable:
            self.usable.append(t)
        self.pyramids.keep({0, *self.usable[-2:]})  # free the frames no longer referenced

    # -- template matching -----------------------------------------------------------------
    def camera_jump(self, img_t, idx, pred):
        """Global shift (2,) px to add to the predictions pred (m, 2) of points idx: template
        matching of the ``reacquire_points`` most textured of them at 1/4 resolution
        (small0: frame 0 at that resolution, :func:`~.brightness.quarter`; 9 x 9 coarse px
        templates, search +-``reacquire_px``); None unless at least 10 of them find a clear
        peak and agree within 1 coarse px."""
        o, q, small0 = self.o, self.q, self.small0
        f = 4
        small_t = quarter(img_t)
        sh, sw = small0.shape
        r, rad = 4, int(np.ceil(o.reacquire_px / f))
        order = np.argsort(-self.texture[idx], kind="stable")[: o.reacquire_points]
        found = []
        for j in order:
            (x0, y0), (xp, yp) = (
                np.rint((q[idx[j]] + 0.5) / f - 0.5).astype(int),
                np.rint((pred[j] + 0.5) / f - 0.5).astype(int),
            )
            if not (r <= x0 < sw - r and r <= y0 < sh - r):
                continue
            ya, yb, xa, xb = yp - r - rad, yp + r + rad + 1, xp - r - rad, xp + r + rad + 1
            if ya < 0 or xa < 0 or yb > sh or xb > sw:
                continue
            tmpl = small0[y0 - r : y0 + r + 1, x0 - r : x0 + r + 1]
            res = cv2.matchTemplate(small_t[ya:yb, xa:xb], tmpl, cv2.TM_CCOEFF_NORMED)
            _, peak, _, (px, py) = cv2.minMaxLoc(res)
            if peak >= o.redetect_ncc:
                found.append((px - rad, py - rad))
        if len(found) < 10:
            return None
        d = np.asarray(found, float)
        jump = np.median(d, axis=0)
        if (np.abs(d - jump).max(axis=1) <= 1).sum() < 10:
            return None
        return jump * f

    def redetect(self, f: _Frame, idx, pred):
        """Template search in frame t for points idx around their predictions pred (n, 2)
        (frame-0 and, once observed after frame 0, last-good templates) -> (found (n,)
        bool, positions (n, 2))."""
        o, t, img_t, w, h = self.o, f.t, f.img, self.w, self.h
        last_t, vel, tmpl0 = self.last_t, self.vel, self.tmpl0
        tmpl_last = self.zl.reshape(self.n, self.size, self.size)
        half = o.template_half
        n = len(idx)
        found = np.zeros(n, bool)
        cand = np.full((n, 2), np.nan)
        gaps = t - last_t[idx]
        for j, i in enumerate(idx):
            if not np.isfinite(pred[j]).all():
                continue
            radius = int(np.ceil(o.search_px + 0.5 * np.linalg.norm(vel[i]) * gaps[j]))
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
            if best_peak < o.redetect_ncc:
                continue
            px, py, peak = _subpixel_peak(best_res)
            best = (x0 + px + half, y0 + py + half, peak)
            if best[2] >= o.redetect_ncc:
                found[j] = True
                cand[j] = best[:2]
        found &= (
            (cand[:, 0] >= 0) & (cand[:, 0] <= w - 1) & (cand[:, 1] >= 0) & (cand[:, 1] <= h - 1)
        )
        return found, cand
