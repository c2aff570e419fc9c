"""Options of the KLT tracker (``klt.py``): one frozen dataclass, units and limits per field.

``KLTTracker(KLTOptions(win=25))`` or ``KLTTracker(win=25)`` (``make_tracker("klt", win=25)``).
Pixels are frame pixels (px) of the batch's raw frames; NCC values are normalised
cross-correlations in -1..1.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..errors import InputError

LK_BACKENDS = ("numba", "opencv")
NORMALIZE_MODES = ("local", "clahe", "none")


@dataclass(frozen=True)
class KLTOptions:
    """The KLT cascade's options (see ``klt.py`` for the cascade they steer)."""

    # -- Lucas-Kanade ------------------------------------------------------------------
    win: int = 21
    """LK window side (px, odd, >= 3; an even value is raised by 1)."""
    levels: int = 2
    """Pyramid levels above full resolution (>= 0) of the recovery passes and backward checks."""
    lk_iterations: int = 8
    """Gauss-Newton iterations per pyramid level (>= 1); fewer when a step < ``lk_eps_px``."""
    lk_eps_px: float = 0.03
    """LK stops when an iteration moves the point less than this (px, > 0)."""
    lk_backend: str = "numba"
    """"numba": LK on pyramids built once per frame, frame 0's windows sampled once per batch
    (``lucas_kanade.py``); "opencv": ``cv2.calcOpticalFlowPyrLK`` (same algorithm, slower)."""

    # -- 1) anchored pass: LK from frame 0 for points seen in frame t-1 or t-2 ---------
    anchor_levels: int = 0
    """Pyramid levels (>= 0, at most ``levels``) of the pass; it starts at the prediction
    (own motion + the camera's: ``motion`` of ``track()`` and ``global_motion``)."""
    anchor_iterations: int = 8
    """LK iterations per level of the pass (>= 1)."""
    anchor_ncc: float = 0.7
    """Accepted at once when the NCC with the frame-0 or last-good template >= this."""
    anchor_jump_px: float = 3.0
    """... and it moved at most this far (px, >= 0) from the prediction + half its own motion."""
    strain_neighbours: int = 8
    """A point's frame-0 window deforms with the ground (``strain.py``): the local affine
    motion fitted to its this many nearest neighbours (0 or >= 4; 0: square windows) seen
    in the last usable frame ..."""
    strain_min: float = 0.04
    """... where it differs from a translation by more than this (largest element of
    |J - I|, >= 0); elsewhere frame 0's square window."""

    # -- acceptance of LK results ------------------------------------------------------
    ncc_min: float = 0.4
    """Accept an LK result when its NCC with a template >= this (and it agrees with its
    neighbours, or passed the backward check)."""
    fb_max_px: float = 0.75
    """Forward-backward error (px, > 0) above this -> FLAG_FB_FAIL."""
    chain_levels: int = 1
    """Pyramid levels (>= 0) of the frame-to-frame LK of the chained pass (its backward check
    runs on all ``levels``: with fewer, wrong tracks in fog pass)."""
    recover_ncc: float = 0.5
    """Accept an LK recovery of a missing point when its NCC >= this."""

    # -- templates and re-detection -----------------------------------------------------
    redetect_ncc: float = 0.6
    """Accept a template re-detection when its NCC peak >= this."""
    redetect_max: int = 200
    """At most this many template searches per frame (>= 0; those missing for the fewest
    frames first)."""
    template_half: int = 10
    """Template = (2 template_half + 1)^2 px (>= 1)."""
    search_px: float = 16
    """Search radius / largest jump from the prediction (px, > 0) + half the own motion."""
    template_update_ncc: float = 0.3
    """A patch becomes the point's "last good" template when its NCC is above this."""

    # -- neighbour coherence -------------------------------------------------------------
    coherence_px: float = 0.75
    """A low-NCC LK result is accepted when its step agrees with the median step of its
    accepted neighbours within this (px, >= 0; 0: no coherence check)."""
    coherence_ncc_min: float = 0.2
    """... and its NCC with a template is at least this (fog guard)."""
    coherence_neighbours: int = 8
    """Neighbours (nearest in frame 0, >= 1) of the coherence check."""
    coherence_radius_px: float = 80.0
    """Neighbours farther than this (frame-0 px, > 0) are ignored."""

    # -- camera motion ---------------------------------------------------------------------
    global_motion: bool = True
    """Estimate each frame's global shift (camera jitter) from the points accepted in the
    anchored pass; it predicts the others."""
    reacquire_fraction: float = 0.2
    """Fewer (share 0..1) confirmed in the anchored pass: look for a camera jump ..."""
    reacquire_points: int = 60
    """... by template matching of this many (>= 10) of the most textured points ..."""
    reacquire_px: float = 64
    """... within this distance (px, > 0) of their prediction."""

    # -- brightness normalisation --------------------------------------------------------
    normalize: str = "local"
    """"local" (mean/std), "clahe" or "none" (``brightness.normalize_frame``)."""
    norm_size: int = 15
    """Box size (px, >= 12) of the local normalisation."""

    # -- unusable frames, missing points ---------------------------------------------------
    min_frame_fraction: float = 0.3
    """Below this share (0..1) of the points passing, a frame is unusable as a whole."""
    min_batch_points: int = 50
    """Smaller sets of missing points skip the LK recovery passes (template search only)."""
    recover_tries: int = 3
    """The LK recovery from frame 0 tries a missing point in this many usable frames (>= 0;
    frames flagged unstable do not count) ..."""
    redetect_tries: int = 0
    """... the template search in this many (>= 0; 0: points lost in unusable frames only,
    e.g. fog: a point the LK passes missed in a clear frame is rarely found by it)."""
    max_gap: int | None = 4
    """Give up a point missing for more frames than this (>= 1; None: never)."""

    # -- execution (the tracks do not depend on these) -------------------------------------
    prefetch: bool = True
    """Prepare (read, normalise, pyramid) frame t+1 in a background thread while frame t is
    tracked."""
    threads: int = 1
    """> 1: LK calls with many points are split over this many threads (pays only on idle
    cores)."""
    thread_min_points: int = 400
    """... when they have at least this many points."""

    def __post_init__(self):
        if self.lk_backend not in LK_BACKENDS:
            raise InputError(
                f"unknown KLT lk_backend {self.lk_backend!r}; expected 'numba' or 'opencv'",
                key="tracking.lk_backend",
            )
        if self.normalize not in NORMALIZE_MODES:
            raise InputError(
                f"unknown KLT normalize mode {self.normalize!r}; expected one of "
                f"{list(NORMALIZE_MODES)}",
                key="tracking.normalize",
            )
        minimum = {
            "win": 3,
            "levels": 0,
            "lk_iterations": 1,
            "anchor_levels": 0,
            "anchor_iterations": 1,
            "strain_neighbours": 0,
            "chain_levels": 0,
            "redetect_max": 0,
            "template_half": 1,
            "coherence_neighbours": 1,
            "reacquire_points": 10,
            "norm_size": 12,
            "min_batch_points": 0,
            "recover_tries": 0,
            "redetect_tries": 0,
            "threads": 1,
            "thread_min_points": 1,
        }
        for name, least in minimum.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise InputError(
                    f"KLT option {name}: expected an integer >= {least}, got {value!r}",
                    key=f"tracking.{name}",
                )
        for name in ("lk_eps_px", "fb_max_px", "search_px", "coherence_radius_px", "reacquire_px"):
            if not getattr(self, name) > 0:
                raise InputError(
                    f"KLT option {name}: expected a number > 0 (px), got {getattr(self, name)!r}",
                    key=f"tracking.{name}",
                )
        if 0 < self.strain_neighbours < 4:
            raise InputError(
                "KLT option strain_neighbours: expected 0 (off) or >= 4 (an affine fit), got "
                f"{self.strain_neighbours!r}",
                key="tracking.strain_neighbours",
            )
        if not self.strain_min >= 0:
            raise InputError(
                f"KLT option strain_min: expected a number >= 0, got {self.strain_min!r}",
                key="tracking.strain_min",
            )
        for name in ("anchor_jump_px", "coherence_px"):
            if not getattr(self, name) >= 0:
                raise InputError(
                    f"KLT option {name}: expected a number >= 0 (px), got {getattr(self, name)!r}",
                    key=f"tracking.{name}",
                )
        for name in ("reacquire_fraction", "min_frame_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                raise InputError(
                    f"KLT option {name}: expected a share in 0..1, got {getattr(self, name)!r}",
                    key=f"tracking.{name}",
                )
        if self.max_gap is not None and (
            isinstance(self.max_gap, bool) or not isinstance(self.max_gap, int) or self.max_gap < 1
        ):
            raise InputError(
                f"KLT option max_gap: expected an integer >= 1 or None, got {self.max_gap!r}",
                key="tracking.max_gap",
            )
        if self.win % 2 == 0:
            object.__setattr__(self, "win", self.win + 1)

    @classmethod
    def names(cls) -> list[str]:
        """The option names, in declaration order."""
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def from_options(cls, options: dict) -> KLTOptions:
        """KLTOptions from a dict of some of the options; unknown names -> InputError."""
        unknown = set(options) - set(cls.names())
        if unknown:
            raise InputError(
                f"unknown KLT options {sorted(unknown)}; expected some of {sorted(cls.names())}",
                key="tracking",
            )
        return cls(**options)

    def replace(self, **changes) -> KLTOptions:
        """A copy with some options changed (checked like the constructor's)."""
        return self.from_options({**dataclasses.asdict(self), **changes})


#: the defaults as a dict (name -> value)
DEFAULT_OPTIONS: dict = dataclasses.asdict(KLTOptions())
