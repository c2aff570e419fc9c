"""Tracker contract: the result container, per-point flags and the tracker registry.

Pixels are ``(x, y)`` = (column, row) with the origin at the centre of the top-left pixel.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol, TypeAlias, runtime_checkable

import numpy as np

from ..errors import ConfigError, DependencyError, InputError

#: Position filled by linear interpolation in time between two good observations.
FLAG_INTERPOLATED = 1
#: Point lost and never recovered in this batch (position is NaN).
FLAG_LOST = 2
#: The frame as a whole could not be tracked/stabilised reliably (fog, snow, jitter).
FLAG_UNSTABLE_FRAME = 4
#: Forward-backward consistency check failed for this point in this frame.
FLAG_FB_FAIL = 8
#: Position taken from a second tracker's motion where the first did not observe the point
#: (:mod:`.gap_fill`); ``quality`` is 0.
FLAG_FILLED = 16

FLAG_NAMES = {
    FLAG_INTERPOLATED: "interpolated",
    FLAG_LOST: "lost",
    FLAG_UNSTABLE_FRAME: "unstable_frame",
    FLAG_FB_FAIL: "fb_fail",
    FLAG_FILLED: "filled",
}


@dataclass
class TrackResult:
    """Trajectories of N points through S frames of one batch.

    xy: (S, N, 2) float64 pixels of each frame (raw, not stabilised); NaN where lost.
    quality: (S, N) float32 in 0..1 (normalised cross-correlation with the frame-0
        template, 0 where lost or interpolated).
    flags: (S, N) uint8 bit set of FLAG_* constants.
    stats: the tracker's per-frame counters of this run, one dict per frame (KLT: frames
        1..S-1, keys ``frame``, ``n_alive``, ``n_accepted``, ... see docs/tracking.md);
        empty when the tracker keeps none.
    seconds: wall time (s) per step of the tracker's frame loop; empty when not measured.
    """

    xy: np.ndarray
    quality: np.ndarray
    flags: np.ndarray
    stats: list = field(default_factory=list, repr=False, compare=False)
    seconds: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        self.xy = np.asarray(self.xy, dtype=np.float64)
        self.quality = np.asarray(self.quality, dtype=np.float32)
        self.flags = np.asarray(self.flags, dtype=np.uint8)
        if self.xy.ndim != 3 or self.xy.shape[2] != 2:
            raise InputError(
                f"TrackResult.xy: expected shape (S, N, 2), got {self.xy.shape}", key="xy"
            )
        s, n = self.xy.shape[:2]
        for name in ("quality", "flags"):
            arr = getattr(self, name)
            if arr.shape != (s, n):
                raise InputError(
                    f"TrackResult.{name}: expected shape {(s, n)}, got {arr.shape}", key=name
                )

    @property
    def n_frames(self) -> int:
        return self.xy.shape[0]

    @property
    def n_points(self) -> int:
        return self.xy.shape[1]

    @property
    def valid(self) -> np.ndarray:
        """(S, N) bool: a finite position that was observed (not interpolated, filled or
        lost)."""
        finite = np.isfinite(self.xy).all(axis=2)
        return finite & ((self.flags & (FLAG_INTERPOLATED | FLAG_LOST | FLAG_FILLED)) == 0)


#: the frames of a batch: S (H, W) uint8 grey images (or RGB where a tracker takes them)
Frames: TypeAlias = Sequence[np.ndarray]
#: (N, 2) float64 px in frame 0
Queries: TypeAlias = np.ndarray
#: ``progress(done, total)`` after each frame, or None
Progress: TypeAlias = Callable[[int, int], None] | None
#: the camera's known motion, (S, 3, 3) homographies frame-0 px -> frame-t px, or None
Motion: TypeAlias = np.ndarray | None


@runtime_checkable
class Tracker(Protocol):
    """Anything that tracks query points from frame 0 through a list of frames.

    A tracker whose ``track`` may run several batches at once in threads of one process
    (its work releasing the GIL) says so with a class attribute ``thread_safe = True``;
    the track stage then runs ``[compute] threads`` batches at once (otherwise one).
    A tracker whose ``quality`` is the NCC of a window of ``match_window`` x
    ``match_window`` px with the frame-0 template says so with that attribute (an odd int);
    each position then gets its matching precision (:mod:`.precision`), else NaN; the
    windows' brightness normalisation is ``match_normalization`` ((mode, box px), default
    ``("local", 15)``).
    """

    def track(
        self, frames: Frames, queries: Queries, *, progress: Progress = None, motion: Motion = None
    ) -> TrackResult:
        """frames: list of S (H, W) uint8 grey images; queries: (N, 2) float64 px in frame 0.

        ``progress(done, total)`` is called after each frame when given. ``motion``: the
        camera's known motion, (S, 3, 3) homographies frame-0 px -> frame-t px (from
        stabilisation); a tracker may use it as a prediction or ignore it.
        """
        ...


# name -> "module:Class" (imported lazily so optional dependencies stay optional)
_REGISTRY: dict[str, str | Callable[..., Tracker]] = {
    "klt": "timelapse_velocity.tracking.klt:KLTTracker",
    "pips2": "timelapse_velocity.tracking.pips2.tracker:Pips2Tracker",
    "klt+pips2": "timelapse_velocity.tracking.gap_fill:klt_filled_by_pips2",
}


def register_tracker(name: str, factory: str | Callable[..., Tracker]) -> None:
    """Register a tracker under ``name``: a callable or a lazy ``"module:Class"`` path."""
    _REGISTRY[name.lower()] = factory


def available_trackers() -> list[str]:
    return sorted(_REGISTRY)


def make_tracker(method: str = "klt", **options) -> Tracker:
    """Build the tracker named ``method`` ("klt" default, "pips2", "klt+pips2") with keyword
    options."""
    key = (method or "klt").lower()
    if key not in _REGISTRY:
        raise ConfigError(
            f"unknown tracking method {method!r}; expected one of {available_trackers()}",
            key="tracking.method",
        )
    factory = _REGISTRY[key]
    if isinstance(factory, str):
        module_name, _, attr = factory.partition(":")
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            raise DependencyError(
                f"tracking method {method!r} needs module {exc.name!r} ({exc}); "
                f"install the optional dependencies of that tracker (e.g. pip install torch)"
            ) from exc
        factory = getattr(module, attr)
    return factory(**options)
