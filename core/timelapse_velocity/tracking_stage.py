"""One tracking batch as a pure, picklable task (the unit the track stage hands to
:func:`timelapse_velocity.execution.map_batches`).

A :class:`TrackBatch` carries everything a worker needs — image paths, the batch's
stabilisation homographies, the query groups in reference-frame pixels, the tracker name and
options — so it runs the same in this process, a local process or a Dask worker. Only one
batch of frames is decoded and held at a time (streaming). The tracker is built once per
process and reused. The frames come from a :class:`~.frame_source.FrameSource` (decoded
ahead in a background thread, the frame shared with the neighbouring batch decoded once).
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

import numpy as np
import pandas as pd

from .config import TrackingSection
from .frame_source import FrameSource
from .stabilize import apply_homography
from .stable_motion import StableMotion, fit_stable_motion
from .tracking import (
    FLAG_FILLED,
    FLAG_LOST,
    FLAG_UNSTABLE_FRAME,
    batch_ranges,
    make_tracker,
    patch_flags,
    patch_median,
    patch_queries,
)
from .tracking.precision import DEFAULT_NORMALIZATION, match_sigma, template_statistics

_TRACKERS: dict = {}
#: changes whenever track_batch turns the same tracker output into different rows (patch
#: medians and flags, shift correction): cached batches are recomputed
ROWS_VERSION = 4  # 4: match_sigma_px from the tracker's own brightness normalisation


@dataclass(frozen=True)
class SequenceOptions:
    """How a sequence is tracked (:func:`sequence_tracking.track_sequence`, the track stage);
    the defaults are project.toml's ``[tracking]`` defaults. ``method``: tracker name
    (:func:`tracking.make_tracker`);
    ``tracker_options``: its keyword options (e.g. ``{"checkpoint": ..., "device": "cpu"}``
    for ``"pips2"``); ``grid_points``: size of the query grid when no queries are given;
    ``batch_frames`` / ``batch_overlap``: the batches (None: the whole sequence is one
    batch); ``patch``: named points are tracked as the median of ``patch`` x ``patch``
    queries 1 px apart; ``shift_correction``: subtract the stable points' residual
    apparent motion per frame, of model ``shift_model`` (:mod:`.stable_motion`)."""

    method: str = TrackingSection.method
    tracker_options: Mapping = field(default_factory=dict)
    grid_points: int = TrackingSection.grid_points
    batch_frames: int | None = TrackingSection.batch_frames
    batch_overlap: int = TrackingSection.batch_overlap
    patch: int = TrackingSection.patch
    shift_correction: bool = TrackingSection.shift_correction
    shift_model: str = TrackingSection.shift_model

    @classmethod
    def from_tracking(cls, tracking: TrackingSection) -> SequenceOptions:
        """The options of a project's ``[tracking]`` section (``project.tracking``)."""
        same = {
            f.name: getattr(tracking, f.name) for f in fields(cls) if f.name != "tracker_options"
        }
        return cls(tracker_options=tracking.tracker_options(), **same)


@dataclass
class TrackBatch:
    """One batch of the track stage.

    ``paths``: the S image files of the batch, ``frames``: DataFrame[frame, time] of them;
    ``H``: (S, 3, 3) raw->reference homographies, ``h_ok``: (S,) bool; ``groups``:
    [(kind, names, (N_k, 2) reference-frame query pixels)], the grid first (patch groups
    hold patch*patch queries per point; a ``"stable"`` group holds single queries inside
    the stable polygons); ``grid_zone``: (N_grid,) zone label, ``stable``: (N_grid,) bool.
    The shift correction (``shift_model``: :data:`stable_motion.MODEL_CHOICES`) uses the
    grid's stable points and the whole ``"stable"`` group.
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
    shift_correction: bool = TrackingSection.shift_correction
    shift_model: str = TrackingSection.shift_model


#: grid zones that are not moving ground (the others are the stable motion's targets)
NOT_MOVING = ("stable", "unassigned")


def stable_correction(
    xy: np.ndarray, stable: np.ndarray, targets: np.ndarray, job
) -> StableMotion | None:
    """The residual motion of the ``stable`` (N,) tracks of ``xy`` (S, N, 2) stabilised px
    that ``job`` (a :class:`TrackBatch`) corrects, or None (no correction: switched off or
    fewer than 5 stable points); ``targets`` (N,) bool: the moving ground's tracks (none:
    every track that is not stable)."""
    if not job.shift_correction or stable.sum() < 5:
        return None
    return fit_stable_motion(xy, stable, job.shift_model, targets if targets.any() else None)


def moving_grid(grid_zone: np.ndarray, n: int) -> np.ndarray:
    """(n,) bool over n >= N_grid columns whose first N_grid are the grid's (zones
    ``grid_zone``): the grid points on moving ground (a zone other than :data:`NOT_MOVING`)."""
    out = np.zeros(n, bool)
    out[: len(grid_zone)] = ~np.isin(np.asarray(grid_zone, dtype=object), NOT_MOVING)
    return out


def _tracker(method: str, options: dict):
    key = (method, repr(sorted(options.items())))
    if key not in _TRACKERS:
        _TRACKERS[key] = make_tracker(method, **options)
    return _TRACKERS[key]


def query_groups(grid: np.ndarray, points=(), *, patch: int) -> list:
    """The query groups of a batch: ``grid`` (N, 2) reference px first, then each
    ``(kind, points)`` of ``points`` that has any: a DataFrame[name, x, y] (named or
    survey points) as ``patch`` x ``patch`` queries per point, an (M, 2) array (e.g. the
    "stable" queries) as single unnamed queries -> [(kind, names, (N_k, 2) reference px)]
    (:class:`TrackBatch`)."""
    groups = [("grid", [""] * len(grid), np.asarray(grid, float).reshape(-1, 2))]
    for kind, pts in points:
        if not len(pts):
            continue
        if isinstance(pts, pd.DataFrame):
            groups.append(
                (kind, list(pts["name"]), patch_queries(pts[["x", "y"]].to_numpy(float), patch))
            )
        else:
            groups.append((kind, [""] * len(pts), np.asarray(pts, float).reshape(-1, 2)))
    return groups


def batch_jobs(
    paths,
    frames: pd.DataFrame,
    H: np.ndarray,
    h_ok: np.ndarray,
    groups_at,
    *,
    grid_zone,
    stable,
    options: SequenceOptions,
) -> list:
    """The sequence cut into overlapping batches (:func:`tracking.batch_ranges`) ->
    [:class:`TrackBatch`]. ``paths`` (n,) images, ``frames`` DataFrame[frame, time] of them,
    ``H`` (n, 3, 3) raw->reference homographies, ``h_ok`` (n,) bool; ``groups_at(start)`` ->
    the query groups (:func:`query_groups`) of the batch starting at image ``start``;
    ``grid_zone`` / ``stable`` (N_grid,) as in :class:`TrackBatch`; ``options``: the tracker,
    the batches (``batch_frames`` None: one batch), the patch and the shift correction."""
    paths, jobs = list(paths), []
    size = options.batch_frames or len(paths)
    overlap = options.batch_overlap if options.batch_frames else 0
    for b, (s0, s1) in enumerate(batch_ranges(len(paths), size, overlap=overlap)):
        jobs.append(
            TrackBatch(
                index=b,
                paths=list(paths[s0:s1]),
                frames=frames[["frame", "time"]].iloc[s0:s1].reset_index(drop=True),
                H=H[s0:s1],
                h_ok=h_ok[s0:s1],
                groups=groups_at(s0),
                grid_zone=grid_zone,
                stable=stable,
                method=options.method,
                options=dict(options.tracker_options),
                patch=options.patch,
                shift_correction=options.shift_correction,
                shift_model=options.shift_model,
            )
        )
    return jobs


def track_batch(job: TrackBatch) -> pd.DataFrame:
    """Track the queries of one batch -> the rows of tracks.parquet for it (columns of
    :func:`track_rows`: pixel positions in the reference frame, raw-frame positions,
    quality, flags, per-frame shift)."""
    tracker = _tracker(job.method, job.options)
    b, groups, Hm = job.index, job.groups, job.H
    q_ref = np.concatenate([g[2] for g in groups])
    q_raw = apply_homography(np.linalg.inv(Hm[0]), q_ref)
    imgs = FrameSource(job.paths)
    first = imgs[0]
    extra = {}
    if "motion" in inspect.signature(tracker.track).parameters:  # registered trackers may not
        extra["motion"] = camera_motion(Hm, job.h_ok)
    try:
        res = tracker.track(imgs, q_raw, **extra)
    finally:
        imgs.close()
    del imgs
    S = len(job.paths)
    sigma = tracking_sigma(tracker, first, q_raw, res.quality)
    xy_ref = np.stack([apply_homography(Hm[s], res.xy[s]) for s in range(S)])
    flags = res.flags.copy()
    for s in range(S):
        if not job.h_ok[s]:
            flags[s] |= FLAG_UNSTABLE_FRAME
    # stable queries: the grid's stable points and every point of a "stable" group
    stable = np.concatenate(
        [
            job.stable if kind == "grid" else np.full(len(q), kind == "stable")
            for kind, _, q in groups
        ]
    )
    # the grid comes first in the groups (TrackBatch); fitted on the positions the tracker
    # gave, not on those a second tracker filled (noisier: tracking/gap_fill.py)
    fit_xy = np.where(((flags & FLAG_FILLED) > 0)[..., None], np.nan, xy_ref)
    motion = stable_correction(fit_xy, stable, moving_grid(job.grid_zone, len(stable)), job)
    frames = job.frames
    parts, off = [], 0
    for kind, names, q in groups:
        n = len(q)
        xy_k, raw_k = xy_ref[:, off : off + n], res.xy[:, off : off + n]
        qual_k, fl_k = res.quality[:, off : off + n], flags[:, off : off + n]
        sig_k = sigma[:, off : off + n]
        if kind not in ("grid", "stable"):
            m = n // (job.patch * job.patch)
            xy_k = patch_median(xy_k, job.patch)
            raw_k = patch_median(raw_k, job.patch)
            qual_k = np.nanmedian(qual_k.reshape(S, m, -1), axis=2)
            sig_k = np.nanmedian(sig_k.reshape(S, m, -1), axis=2)
            fl_k = patch_flags(fl_k, res.xy[:, off : off + n], job.patch)
        # corrected at the (patch-median) position, as relabel_rows redoes it
        corrected = xy_k if motion is None else motion.apply(xy_k)
        parts.append(
            track_rows(
                b,
                kind,
                names,
                frames,
                corrected,
                raw_k,
                qual_k,
                fl_k,
                sig_k,
                base_id=b * 1_000_000 + off,
                shift=xy_k - corrected,
                zone=job.grid_zone if kind == "grid" else [kind] * n if kind == "stable" else None,
            )
        )
        off += n
    return pd.concat(parts, ignore_index=True)


def tracking_sigma(tracker, first: np.ndarray, q_raw: np.ndarray, quality: np.ndarray):
    """(S, N) per-axis matching precision (px) of the positions of ``quality`` (S, N) for
    queries ``q_raw`` (N, 2) raw px of the batch's first frame ``first`` (H, W) uint8
    (:mod:`tracking.precision`); NaN for a tracker without ``match_window``."""
    win = getattr(tracker, "match_window", None)
    if not win:
        return np.full(quality.shape, np.nan, np.float32)
    norm = getattr(tracker, "match_normalization", DEFAULT_NORMALIZATION)
    var, trinv = template_statistics(first, q_raw, int(win), norm)
    return match_sigma(quality, var, trinv, int(win))


def camera_motion(H: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(S, 3, 3) homographies raw frame-0 px -> raw frame-s px from the batch's raw->reference
    homographies ``H`` (S, 3, 3); a frame that could not be stabilised (``ok`` False) gets the
    motion of the last frame before it that could (identity when none)."""
    out = np.repeat(np.eye(3)[None], len(H), axis=0)
    last = np.eye(3)
    for s in range(len(H)):
        if ok[s] and ok[0] and np.isfinite(H[s]).all():
            last = np.linalg.inv(H[s]) @ H[0]
            last = last / last[2, 2]
        out[s] = last
    return out


def track_rows(batch, kind, names, frames, xy, raw, quality, flags, sigma, *, base_id, shift, zone):
    """Rows of tracks.parquet for one query group of one batch: (S, N) arrays -> S*N rows;
    ``shift`` (S, N, 2) px: the stable-motion correction subtracted from each position;
    ``sigma`` (S, N) px: the matching precision (:func:`tracking_sigma`)."""
    S, N = xy.shape[:2]
    ids = base_id + np.arange(N)
    times = pd.DatetimeIndex(pd.to_datetime(frames["time"]))
    if times.tz is None:
        times = times.tz_localize("UTC")
    point = np.tile(np.arange(N), S)
    x, y = xy[..., 0].ravel(), xy[..., 1].ravel()
    fl = flags.ravel().astype(np.uint8)
    return pd.DataFrame(
        {
            "batch": np.repeat(np.int32(batch), S * N),
            "track_id": np.tile(ids, S).astype(np.int64),
            "point_index": point.astype(np.int32),
            "kind": _strings([kind], np.zeros(S * N, np.int64)),
            "name": _strings(names, point),
            "frame": np.repeat(frames["frame"].to_numpy(np.int32), N),
            "time": times.repeat(N),
            "x_raw": raw[..., 0].ravel(),
            "y_raw": raw[..., 1].ravel(),
            "x": x,
            "y": y,
            "quality": quality.ravel().astype(np.float32),
            "match_sigma_px": sigma.ravel().astype(np.float32),
            "flags": fl,
            "shift_x": shift[..., 0].ravel(),
            "shift_y": shift[..., 1].ravel(),
            "image_zone": _strings(zone, point)
            if zone is not None
            else _strings([""], np.zeros(S * N, np.int64)),
            "valid": np.isfinite(x)
            & np.isfinite(y)
            & ((fl & (FLAG_LOST | FLAG_UNSTABLE_FRAME)) == 0),
        }
    )


def _strings(values, index: np.ndarray) -> pd.Series:
    """A string column: values[index] (index (n,) int), the values converted to pandas'
    string type once each (converting n Python strings costs ~2 ms per 40,000)."""
    return pd.Series(np.asarray(list(values), dtype=object)).take(index).reset_index(drop=True)


def relabel_rows(
    rows: pd.DataFrame, grid_zone: np.ndarray, stable: np.ndarray, job
) -> pd.DataFrame:
    """One batch's rows (:func:`track_batch`'s, perhaps read back from the cache) with the
    grid's zone labels ``grid_zone`` (N_grid,) and the per-frame shift correction (as
    ``job``, a :class:`TrackBatch`, sets it) refitted on the ``stable`` (N_grid,) grid
    points and the batch's ``"stable"`` group: the rows
    :func:`track_batch` gives for these zones
    (to ~1e-12 px). The tracker's output does not depend on the zones, so cached batches stay
    valid when the zones, or the geometry that places them in the image, change."""
    rows = rows.copy()
    frames = np.unique(rows["frame"].to_numpy())
    fidx = np.searchsorted(frames, rows["frame"].to_numpy())
    xu = rows["x"].to_numpy(float) + rows["shift_x"].to_numpy(float)  # before the correction
    yu = rows["y"].to_numpy(float) + rows["shift_y"].to_numpy(float)
    kind = rows["kind"].to_numpy(object)
    grid = kind == "grid"
    extra = kind == "stable"  # single queries inside the stable polygons: stable by definition
    point_all = rows["point_index"].to_numpy()
    point = point_all[grid]
    n_grid = len(grid_zone)
    n_extra = int(point_all[extra].max()) + 1 if extra.any() else 0
    stable = np.concatenate([np.asarray(stable, bool), np.ones(n_extra, bool)])
    # the columns track_batch fits on: the grid's points, then the stable group's, without
    # the positions a second tracker filled
    use = (grid | extra) & ((rows["flags"].to_numpy() & FLAG_FILLED) == 0)
    col = np.where(grid, point_all, n_grid + point_all)[use]
    xy = np.full((len(frames), n_grid + n_extra, 2), np.nan)
    xy[fidx[use], col, 0] = xu[use]
    xy[fidx[use], col, 1] = yu[use]
    motion = stable_correction(xy, stable, moving_grid(grid_zone, len(stable)), job)
    x, y = xu, yu
    if motion is not None:
        C = motion.corrections[fidx]  # (rows, 3, 3)
        w = C[:, 2, 0] * xu + C[:, 2, 1] * yu + C[:, 2, 2]
        x = (C[:, 0, 0] * xu + C[:, 0, 1] * yu + C[:, 0, 2]) / w
        y = (C[:, 1, 0] * xu + C[:, 1, 1] * yu + C[:, 1, 2]) / w
    rows["shift_x"], rows["shift_y"] = xu - x, yu - y
    rows["x"], rows["y"] = x, y
    if n_grid:
        zone = rows["image_zone"].to_numpy(object).copy()
        zone[grid] = np.asarray(grid_zone, dtype=object)[point]
        rows["image_zone"] = zone
    return rows
