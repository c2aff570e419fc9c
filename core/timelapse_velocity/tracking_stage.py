"""One tracking batch as a pure, picklable task (the unit the track stage hands to
:func:`timelapse_velocity.execution.map_batches`).

A :class:`TrackBatch` carries everything a worker needs — image paths, the batch's
stabilisation homographies, the query groups in reference-frame pixels, the tracker name and
options — so it runs the same in this process, a local process or a Dask worker. Only one
batch of frames is decoded and held at a time (streaming). The tracker is built once per
process and reused.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

_TRACKERS: dict = {}


@dataclass
class TrackBatch:
    """One batch of the track stage.

    ``paths``: the S image files of the batch, ``frames``: DataFrame[frame, time] of them;
    ``H``: (S, 3, 3) raw->reference homographies, ``h_ok``: (S,) bool; ``groups``:
    [(kind, names, (N_k, 2) reference-frame query pixels)], the grid first (patch groups
    hold patch*patch queries per point); ``grid_zone``: (N_grid,) zone label, ``stable``:
    (N_grid,) bool.
    """

    index: int
    paths: list
    frames: pd.DataFrame
    H: np.ndarray
    h_ok: np.ndarray
    groups: list
    grid_zone: np.ndarray
    stable: np.ndarray
    method: str = "klt"
    options: dict = field(default_factory=dict)
    patch: int = 3
    shift_correction: bool = True


def _tracker(method: str, options: dict):
    from .tracking import make_tracker

    key = (method, repr(sorted(options.items())))
    if key not in _TRACKERS:
        _TRACKERS[key] = make_tracker(method, **options)
    return _TRACKERS[key]


def track_batch(job: TrackBatch) -> pd.DataFrame:
    """Track the queries of one batch -> the rows of tracks.parquet for it (columns of
    ``stages._track_rows``: pixel positions in the reference frame, raw-frame positions,
    quality, flags, per-frame shift)."""
    from .frames import read_image
    from .stabilize import apply_homography, shift_correction
    from .stages import _track_rows
    from .tracking import FLAG_UNSTABLE_FRAME, patch_median

    tracker = _tracker(job.method, job.options)
    b, groups, Hm = job.index, job.groups, job.H
    q_ref = np.concatenate([g[2] for g in groups])
    q_raw = apply_homography(np.linalg.inv(Hm[0]), q_ref)
    imgs = [read_image(p, gray=True) for p in job.paths]
    res = tracker.track(imgs, q_raw)
    del imgs
    S = len(job.paths)
    xy_ref = np.stack([apply_homography(Hm[s], res.xy[s]) for s in range(S)])
    flags = res.flags.copy()
    for s in range(S):
        if not job.h_ok[s]:
            flags[s] |= FLAG_UNSTABLE_FRAME
    n_grid = len(groups[0][2])
    shift = np.zeros((S, 2))
    if job.shift_correction and job.stable.sum() >= 5:
        shift = np.nan_to_num(shift_correction(xy_ref[:, :n_grid], job.stable))
        xy_ref = xy_ref - shift[:, None, :]
    frames = job.frames
    parts, off = [], 0
    for kind, names, q in groups:
        n = len(q)
        xy_k, raw_k = xy_ref[:, off:off + n], res.xy[:, off:off + n]
        qual_k, fl_k = res.quality[:, off:off + n], flags[:, off:off + n]
        if kind != "grid":
            m = n // (job.patch * job.patch)
            xy_k = patch_median(xy_k, job.patch)
            raw_k = patch_median(raw_k, job.patch)
            qual_k = np.nanmedian(qual_k.reshape(S, m, -1), axis=2)
            fl_k = np.bitwise_or.reduce(fl_k.reshape(S, m, -1), axis=2)
        parts.append(_track_rows(b, kind, names, frames, xy_k, raw_k, qual_k, fl_k,
                                 base_id=b * 1_000_000 + off, shift=shift,
                                 zone=job.grid_zone if kind == "grid" else None))
        off += n
    return pd.concat(parts, ignore_index=True)
