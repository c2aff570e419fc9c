"""NaN-aware statistics that stay silent on all-NaN slices and are safe to call from threads.

``warnings.catch_warnings`` swaps process-wide state and is not thread-safe: batches
tracked in threads at once let NumPy's "All-NaN slice encountered" RuntimeWarning through
it. These functions do not warn in the first place.
"""

from __future__ import annotations

import numpy as np


def nanmedian(a, axis: int) -> np.ndarray:
    """``np.nanmedian(a, axis)`` (a float array), NaN for all-NaN slices, without a warning."""
    a = np.asarray(a, dtype=np.float64)
    empty = np.isnan(a).all(axis=axis, keepdims=True)
    if not empty.any():
        return np.nanmedian(a, axis=axis)
    out = np.nanmedian(np.where(empty, 0.0, a), axis=axis)
    out[np.squeeze(empty, axis=axis)] = np.nan
    return out
