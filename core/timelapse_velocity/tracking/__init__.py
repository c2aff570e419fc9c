"""Point tracking: the Tracker contract, the classical KLT default, query layouts.

``make_tracker("klt")`` (default) or ``make_tracker("pips2", ...)`` (PIPs++ in ``pips2/``,
imported lazily because it needs torch), ``make_tracker("klt+pips2", ...)`` (KLT with the
frames it did not observe filled from PIPs++, ``gap_fill.py``).
"""

from .base import (
    FLAG_FB_FAIL,
    FLAG_FILLED,
    FLAG_INTERPOLATED,
    FLAG_LOST,
    FLAG_NAMES,
    FLAG_UNSTABLE_FRAME,
    Tracker,
    TrackResult,
    available_trackers,
    make_tracker,
    register_tracker,
)
from .queries import (
    batch_ranges,
    default_mask,
    grid_queries,
    patch_flags,
    patch_median,
    patch_queries,
    zone_queries,
)

__all__ = [
    "FLAG_FB_FAIL",
    "FLAG_FILLED",
    "FLAG_INTERPOLATED",
    "FLAG_LOST",
    "FLAG_NAMES",
    "FLAG_UNSTABLE_FRAME",
    "Tracker",
    "TrackResult",
    "available_trackers",
    "make_tracker",
    "register_tracker",
    "batch_ranges",
    "default_mask",
    "grid_queries",
    "patch_flags",
    "patch_median",
    "patch_queries",
    "zone_queries",
]
