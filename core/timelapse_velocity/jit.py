"""Compiled loops (numba) with an on-disk cache where one can be written.

``compiled(**options)`` is ``numba.njit(cache=True, nogil=True, **options)``, except where
numba finds no writable cache location for the source file (a read-only installation and
no writable home directory, e.g. a service account): then the functions are compiled in
each process instead (a few seconds at the first call) rather than failing at import.
"""

from __future__ import annotations

import logging

from numba import njit

log = logging.getLogger(__name__)

#: ``fastmath`` flags for numeric kernels: reordered and fused float arithmetic (vectorised
#: sums), but NaN/inf kept meaningful - kernels that test for them stay correct (full
#: ``fastmath`` lets LLVM drop those tests)
FAST_MATH = frozenset({"contract", "reassoc", "arcp", "nsz", "afn"})


def compiled(*, fast: bool = False, **options):
    """Decorator: ``njit(cache=True, nogil=True, **options)``, uncached where no cache
    location is available; ``fast``: with the :data:`FAST_MATH` flags."""
    if fast:
        options["fastmath"] = set(FAST_MATH)

    def decorate(fn):
        try:
            return njit(cache=True, nogil=True, **options)(fn)
        except RuntimeError as e:  # numba: "cannot cache function ...: no locator"
            log.info(
                "numba cache unavailable for %s (%s); compiling per process", fn.__qualname__, e
            )
            return njit(cache=False, nogil=True, **options)(fn)

    return decorate
