"""Gap filling: the frames where a primary tracker has no position, from a second tracker.

KLT is precise where it holds (stable-ground noise about half of PIPs++'s on real frames)
but gives a point up where the ground's appearance changes (low sun after an overcast week,
fresh snow, the weeks after fog); PIPs++ always returns a position, noisier. A filled
trajectory keeps every position the primary gave (observed, or interpolated in time between
two observations: on ground moving steadily that is closer than a noisier tracker's step)
and, in the frames where it has none (lost, given up), takes the secondary's position
shifted so that it joins the primary's: the offset primary - secondary is measured in the
observed frames on either side of a gap, interpolated linearly in frame index across it and
held constant after the last observed frame. A constant (or, inside a gap, linearly
drifting) disagreement between the two trackers therefore never enters the filled
positions; only the secondary's motion since the last observation does.

Filled positions are flagged :data:`FLAG_FILLED`, their ``quality`` is 0 (no match with the
frame-0 template was measured), so their matching precision is the weakest a template gives.
Pixels are ``(x, y)`` = (column, row), raw frame pixels of the batch.
"""

from __future__ import annotations

import inspect

import numpy as np

from ..errors import InputError
from .base import (
    FLAG_FILLED,
    FLAG_INTERPOLATED,
    FLAG_LOST,
    Frames,
    Motion,
    Progress,
    Queries,
    Tracker,
    TrackResult,
    make_tracker,
)


def fill_gaps(primary: TrackResult, secondary: TrackResult) -> TrackResult:
    """``primary``'s trajectories with the frames where they have no finite position taken
    from ``secondary`` (both (S, N) of the same queries) shifted onto them -> a new
    TrackResult (the primary's stats and timings kept). A frame where the secondary has no
    finite position either stays as the primary left it."""
    if primary.xy.shape != secondary.xy.shape:
        raise InputError(
            f"gap filling needs two tracks of the same points and frames; got (S, N, 2) "
            f"{primary.xy.shape} and {secondary.xy.shape}",
            key="xy",
        )
    observed = primary.valid  # (S, N)
    offset = _joining_offsets(primary.xy - secondary.xy, observed)
    missing = ~np.isfinite(primary.xy).all(axis=2)
    fill = missing & np.isfinite(secondary.xy).all(axis=2) & np.isfinite(offset).all(axis=2)
    xy = primary.xy.copy()
    xy[fill] = secondary.xy[fill] + offset[fill]
    quality = np.where(fill, np.float32(0), primary.quality)
    flags = primary.flags.copy()
    flags[fill] = (flags[fill] & ~np.uint8(FLAG_INTERPOLATED | FLAG_LOST)) | FLAG_FILLED
    return TrackResult(xy, quality, flags, stats=primary.stats, seconds=dict(primary.seconds))


def _joining_offsets(diff: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """(S, N, 2) offsets primary - secondary per frame: ``diff`` where ``observed`` (S, N),
    linear in frame index between two observed frames, the last observed value after the
    last one, the first before the first; NaN for a point never observed."""
    s, n = observed.shape
    frames = np.arange(s, dtype=float)
    out = np.full(diff.shape, np.nan)
    for j in range(n):
        seen = np.flatnonzero(observed[:, j] & np.isfinite(diff[:, j]).all(axis=1))
        if len(seen) == 0:
            continue
        for axis in range(2):
            out[:, j, axis] = np.interp(frames, seen, diff[seen, j, axis])
    return out


class GapFillTracker:
    """Track with ``primary``, then fill the frames where it has no position from ``secondary``
    (:func:`fill_gaps`). The primary's matching-precision attributes (``match_window``,
    ``match_normalization``) and ``version`` are exposed as its own (the version with the
    secondary's); it is thread-safe when both trackers are."""

    def __init__(self, primary: Tracker, secondary: Tracker):
        self.primary, self.secondary = primary, secondary
        self.thread_safe = bool(
            getattr(primary, "thread_safe", False) and getattr(secondary, "thread_safe", False)
        )
        for name in ("match_window", "match_normalization"):
            if hasattr(primary, name):
                setattr(self, name, getattr(primary, name))
        self.version = f"fill:{getattr(primary, 'version', '')}+{getattr(secondary, 'version', '')}"

    def track(
        self, frames: Frames, queries: Queries, *, progress: Progress = None, motion: Motion = None
    ) -> TrackResult:
        """frames: S (H, W) uint8 grey images; queries (N, 2) px in frame 0 -> the primary's
        TrackResult with its gaps filled (:func:`fill_gaps`). The secondary tracks only the
        queries the primary left without a position in some frame (none when there are
        none): a secondary that tracks each query on its own, as PIPs++ does, gives them
        the same positions as with all queries. ``progress(done, total)`` counts both
        passes (``done`` of ``total`` of pass k reported as ``k * total + done`` of
        ``2 total``); ``motion`` goes to each tracker that takes it."""
        queries = np.asarray(queries, dtype=np.float64)
        first = self._run(self.primary, frames, queries, progress, motion, 0)
        need = ~np.isfinite(first.xy).all(axis=2).all(axis=0)  # (N,) a frame without one
        if not need.any():
            if progress is not None:
                progress(2, 2)
            return first
        part = self._run(self.secondary, frames, queries[need], progress, motion, 1)
        xy = np.full(first.xy.shape, np.nan)
        xy[:, need] = part.xy
        return fill_gaps(first, TrackResult(xy, np.zeros(xy.shape[:2]), np.zeros(xy.shape[:2])))

    @staticmethod
    def _run(tracker, frames, queries, progress, motion, k: int) -> TrackResult:
        """``tracker.track`` as pass ``k`` of two (progress and motion passed on)."""
        extra = {}
        if "motion" in inspect.signature(tracker.track).parameters:
            extra["motion"] = motion
        if progress is not None:
            extra["progress"] = lambda done, total: progress(k * total + done, 2 * total)
        return tracker.track(frames, queries, **extra)


def klt_filled_by_pips2(
    checkpoint, *, device: str = "auto", klt: dict | None = None, pips2: dict | None = None
) -> GapFillTracker:
    """The ``"klt+pips2"`` tracker: KLT (``klt``: its options) with the points it gives up
    continued by PIPs++ (``checkpoint``: the official ``model-*.pth``; ``device``;
    ``pips2``: the other options of :class:`pips2.tracker.Pips2Tracker`)."""
    return GapFillTracker(
        make_tracker("klt", **(klt or {})),
        make_tracker("pips2", checkpoint=checkpoint, device=device, **(pips2 or {})),
    )
