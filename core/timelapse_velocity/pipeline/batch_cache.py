"""Incremental tracking: each tracking batch's rows are kept in ``work/batches/<key>.parquet``
under a key of everything its tracked positions depend on, and read back while the key holds."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

from .. import __version__
from ..tracking_stage import ROWS_VERSION, _tracker
from .state import file_signature

#: query groups placed through the geometry (the reference rendering): tracked after the
#: grid and named points, so that a batch tracked without them (an image-plane run to which a
#: point cloud was added) is completed rather than recomputed
GEOMETRY_KINDS = ("stable", "survey")


def batch_plan(job, cache: Path, force: bool) -> list:
    """How one batch's rows are got: [(cache key, job, track-id offset)]. Normally the batch
    itself; when only its grid and named points are cached (tracked before the stable-zone
    and survey points could be placed: an image-plane run to which a point cloud was added),
    that part plus a job for the :data:`GEOMETRY_KINDS` groups alone (their track ids
    shifted to where the whole batch puts them; :func:`tracking_stage.relabel_rows` refits
    the shift correction over both)."""
    key = batch_key(job)
    kinds = [k for k, _, _ in job.groups]
    if force or not set(kinds) & set(GEOMETRY_KINDS) or (cache / f"{key}.parquet").exists():
        return [(key, job, 0)]
    base = dataclasses.replace(job, groups=[g for g in job.groups if g[0] not in GEOMETRY_KINDS])
    base_key = batch_key(base)
    if not (cache / f"{base_key}.parquet").exists():
        return [(key, job, 0)]
    placed = dataclasses.replace(
        job,
        groups=[("grid", [], np.zeros((0, 2)))] + [g for g in job.groups if g[0] in GEOMETRY_KINDS],
        grid_zone=np.empty(0, dtype=object),
        stable=np.zeros(0, bool),
    )
    offset = sum(len(q) for k, _, q in job.groups if k not in GEOMETRY_KINDS)
    return [(base_key, base, 0), (batch_key(placed), placed, offset)]


def batch_key(job) -> str:
    """Hash of everything a tracking batch's tracked positions depend on (files,
    homographies, queries, tracker settings and algorithm version, the rows' rules, software
    version); not the zones, which :func:`tracking_stage.relabel_rows` applies afterwards."""
    h = hashlib.sha256()
    h.update(
        json.dumps(
            {
                "version": __version__,
                "rows_version": ROWS_VERSION,
                "index": job.index,
                "method": job.method,
                "tracker_version": getattr(_tracker(job.method, job.options), "version", ""),
                "options": repr(sorted(job.options.items())),
                "patch": job.patch,
                "shift": job.shift_correction,
                "files": [file_signature(Path(p)) for p in job.paths],
                "frames": job.frames["frame"].tolist(),
                "times": [str(t) for t in job.frames["time"]],
                "kinds": [(k, list(map(str, names))) for k, names, _ in job.groups],
            },
            sort_keys=True,
            default=str,
        ).encode()
    )
    for arr in [job.H, job.h_ok] + [q for _, _, q in job.groups]:
        h.update(np.ascontiguousarray(arr).tobytes())
    # not the zones (grid_zone, stable): relabel_rows applies them to the cached rows, so a
    # batch stays valid when the zones, or the geometry that places them, change
    return h.hexdigest()[:32]
