"""Hypothesis strategies shared by the property tests: camera angles and lenses."""

from __future__ import annotations

from hypothesis import strategies as st

#: (azimuth, pitch, roll) deg of any camera that looks at the ground or the sky
angles = st.tuples(st.floats(0, 359.999), st.floats(-80, 80), st.floats(-60, 60))


def lens(k1=(-0.1, 0.1), k2=(0.0, 0.02), p=1e-3):
    """OpenCV distortion coefficients [k1, k2, p1, p2, 0] with k1, k2 in the given ranges
    and |p1|, |p2| <= ``p``."""
    return st.tuples(st.floats(*k1), st.floats(*k2), st.floats(-p, p), st.floats(-p, p)).map(
        lambda d: [*d, 0.0]
    )
