"""Compiled loops of :mod:`~timelapse_velocity.tracking.similarity` (numba, ``jit.compiled``).

Windows and templates as float32 rows of k px; a unit row: minus its mean, over its norm.
"""

from __future__ import annotations

import numpy as np

from ..jit import compiled

FLAT = 1e-6  # a window whose sum of squared deviations is below this is flat (NCC 0)


@compiled(fast=True)
def _unit_into(src, dst):
    """Unit row of src (k,) float32 into dst (k,) float32."""
    k = src.shape[0]
    s = 0.0
    for j in range(k):
        s += src[j]
    mean = np.float32(s / k)
    ss = 0.0
    for j in range(k):
        d = src[j] - mean
        dst[j] = d
        ss += d * d
    scale = np.float32(1.0 / np.sqrt(ss)) if ss > FLAT else np.float32(0.0)
    for j in range(k):
        dst[j] *= scale


@compiled(fast=True)
def unit_rows(windows):
    """(m, k) float32 windows -> (m, k) float32 unit rows."""
    out = np.empty(windows.shape, np.float32)
    for i in range(windows.shape[0]):
        _unit_into(windows[i], out[i])
    return out


@compiled(fast=True)
def ncc_two(windows, pick, z0, zl, rows, out):
    """NCC of the windows windows[pick[i]] ((M, k) float32; pick (m,) int) with two
    templates of each: unit rows z0[rows[i]] and zl[rows[i]] ((N, k) float32; rows (m,)
    int) -> (c0 (m,), cl (m,) float64); the unit row of window pick[i] is written to
    out[rows[i]] ((N, k) float32)."""
    m = pick.shape[0]
    k = windows.shape[1]
    c0 = np.empty(m)
    cl = np.empty(m)
    for i in range(m):
        u = out[rows[i]]
        _unit_into(windows[pick[i]], u)
        a = z0[rows[i]]
        b = zl[rows[i]]
        s0 = 0.0
        s1 = 0.0
        for j in range(k):
            s0 += a[j] * u[j]
            s1 += b[j] * u[j]
        c0[i] = s0
        cl[i] = s1
    return c0, cl


@compiled()
def copy_rows(dst, dst_rows, src, src_rows):
    """dst[dst_rows[i]] = src[src_rows[i]] for each i (2-D arrays of one row length; a
    compiled loop: NumPy's fancy-index assignment of long rows is ~3x slower)."""
    for i in range(dst_rows.shape[0]):
        a = dst[dst_rows[i]]
        b = src[src_rows[i]]
        for k in range(a.shape[0]):
            a[k] = b[k]
