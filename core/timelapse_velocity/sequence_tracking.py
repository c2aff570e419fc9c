"""Track an image sequence the way the track stage does, without a project: for scripts and
notebooks (docs/library.md).

Every frame is stabilised to a reference frame (:func:`stabilize.estimate_homographies`:
raw frame px -> reference px, moving ground left out), the query points are tracked batch
by batch (:mod:`tracking_stage`: the same :class:`~tracking_stage.TrackBatch` and
:func:`~tracking_stage.track_batch` the stage runs), mapped into the reference frame and
corrected for the residual motion of the stable points (:mod:`stable_motion`).

Pixels are ``(x, y)`` = (column, row), origin at the centre of the top-left pixel; query
points, masks and the ``x, y`` of the result are in the reference frame.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pandas as pd

from .errors import InputError
from .frame_source import gray_frame
from .frames import read_image
from .stabilize import H_COLUMNS, estimate_homographies
from .tracking import default_mask, grid_queries
from .tracking_stage import SequenceOptions, batch_jobs, query_groups, track_batch

log = logging.getLogger(__name__)


@dataclass
class SequenceTracks:
    """Result of :func:`track_sequence`.

    tracks: one row per point per frame of its batch, the columns of the track stage's
    tracks.parquet: batch, track_id (batch * 1,000,000 + query index), point_index, kind
    ("grid" or "named"), name, frame (index into the images), time, x_raw, y_raw (px in the
    frame itself), x, y (reference-frame px, stabilised and shift-corrected), quality
    (0..1), flags (:data:`tracking.FLAG_NAMES` bits), shift_x, shift_y (px, subtracted),
    image_zone ("stable" / "unassigned"), valid (finite, not lost, frame stabilised).
    homographies: :func:`stabilize.estimate_homographies` rows (frame = image index).
    queries: (N, 2) grid queries (reference px); stable: (N,) bool, the queries of the
    shift correction; mask: (H, W) bool usable area; stabilize_mask: (H, W) bool, the area
    the homographies rest on; reference: index of the reference image.
    """

    tracks: pd.DataFrame
    homographies: pd.DataFrame
    queries: np.ndarray
    stable: np.ndarray
    mask: np.ndarray
    stabilize_mask: np.ndarray
    reference: int

    def positions(self, batch: int = 0, kind: str = "grid", *, raw: bool = False) -> np.ndarray:
        """(S, N, 2) px of one batch's points of ``kind`` (S its frames, N its points in
        query order): reference-frame x, y, or with ``raw`` the frames' own x_raw, y_raw."""
        g = self._group(batch, kind)
        cols = ["x_raw", "y_raw"] if raw else ["x", "y"]
        s = g["frame"].nunique()
        return g[cols].to_numpy(float).reshape(s, -1, 2)

    def column(self, name: str, batch: int = 0, kind: str = "grid") -> np.ndarray:
        """(S, N) values of column ``name`` (e.g. "flags", "valid", "quality")."""
        g = self._group(batch, kind)
        return g[name].to_numpy().reshape(g["frame"].nunique(), -1)

    def _group(self, batch, kind) -> pd.DataFrame:
        t = self.tracks
        g = t[(t["batch"] == batch) & (t["kind"] == kind)]
        if g.empty:
            raise InputError(
                f"no {kind!r} tracks in batch {batch}; batches "
                f"{sorted(t['batch'].unique())}, kinds {sorted(t['kind'].unique())}",
                key="batch",
            )
        return g


def _named_points(points) -> pd.DataFrame:
    if points is None:
        return pd.DataFrame(columns=["name", "x", "y"])
    if isinstance(points, Mapping):
        xy = np.asarray(list(points.values()), float).reshape(-1, 2)
        return pd.DataFrame({"name": [str(k) for k in points], "x": xy[:, 0], "y": xy[:, 1]})
    df = pd.DataFrame(points)
    missing = [c for c in ("name", "x", "y") if c not in df.columns]
    if missing:
        raise InputError(
            f"points lack column(s) {missing}; expected name, x, y "
            "(reference-frame px) or a mapping name -> (x, y)",
            key="points",
        )
    return pd.DataFrame(
        {"name": df["name"].astype(str), "x": df["x"].astype(float), "y": df["y"].astype(float)}
    )


def _pixel_mask(mask, shape, what: str) -> np.ndarray:
    m = np.asarray(mask, dtype=bool)
    if m.shape != tuple(shape):
        raise InputError(
            f"{what} is {m.shape[1] if m.ndim == 2 else m.shape} px; expected "
            f"the reference image's {shape[1]}x{shape[0]} (H, W) bool array",
            key=what,
        )
    return m


def _at(mask: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """mask values at the nearest pixels of ``xy`` (N, 2); False outside the image."""
    col, row = np.rint(xy[:, 0]), np.rint(xy[:, 1])
    inside = (col >= 0) & (col < mask.shape[1]) & (row >= 0) & (row < mask.shape[0])
    out = np.zeros(len(xy), bool)
    out[inside] = mask[row[inside].astype(int), col[inside].astype(int)]
    return out


def track_sequence(
    images,
    *,
    times=None,
    queries=None,
    points=None,
    reference: int = 0,
    mask=None,
    exclude=None,
    stable=None,
    options: SequenceOptions = SequenceOptions(),
) -> SequenceTracks:
    """Stabilise and track a sequence of images -> :class:`SequenceTracks`.

    images: image files (any OpenCV format) or arrays ((H, W) grey or (H, W, 3) RGB uint8),
    all of one size, in time order. times: their times (tz-aware, e.g. ISO text with
    offsets; mixed offsets are converted to UTC; naive times are taken as UTC, as in the
    track stage), needed for velocities; None leaves ``time`` NaT.
    queries: (N, 2) reference-frame px of the points to track; None: a grid of about
    ``options.grid_points`` inside ``mask`` (:func:`tracking.grid_queries`). points: named
    points tracked as patches (DataFrame[name, x, y] or mapping name -> (x, y), reference
    px; kind "named"). reference: index of the reference image. mask: (H, W) bool usable
    area (default: :func:`tracking.default_mask` of the reference image, no banner, no
    sky). exclude: (H, W) bool pixels left out of the stabilisation (moving ground).
    stable: the points of the shift correction, (N,) bool per query or an (H, W) bool mask
    of the reference image; None: the queries outside ``exclude`` when it is given, else
    no shift correction.
    """
    images = list(images)
    n = len(images)
    if n < 2:
        raise InputError(f"expected at least 2 images, got {n}", key="images")
    if not 0 <= reference < n:
        raise InputError(f"reference {reference} outside 0..{n - 1}", key="reference")

    def load_gray(i):
        img = images[i]
        return gray_frame(img) if isinstance(img, np.ndarray) else read_image(img, gray=True)

    ref = images[reference]
    ref_img = ref if isinstance(ref, np.ndarray) else read_image(ref)
    h, w = ref_img.shape[:2]
    mask = default_mask(ref_img) if mask is None else _pixel_mask(mask, (h, w), "mask")
    stab_mask = mask
    if exclude is not None:
        exclude = _pixel_mask(exclude, (h, w), "exclude")
        stab_mask = mask & ~exclude
    if times is None:
        times = [pd.NaT] * n
    times = list(times)
    if len(times) != n:
        raise InputError(f"expected one time per image ({n}), got {len(times)}", key="times")
    try:
        stamps = pd.to_datetime(times)  # one time zone (or none)
    except ValueError:  # mixed offsets, e.g. across DST
        stamps = pd.to_datetime(times, utc=True)
    frames = pd.DataFrame({"frame": np.arange(n), "time": stamps})

    H = estimate_homographies(load_gray, n, reference, mask=stab_mask)
    Hm = H[H_COLUMNS].to_numpy(float).reshape(-1, 3, 3)
    h_ok = H["ok"].to_numpy(bool)
    if queries is None:
        queries = grid_queries(w, h, options.grid_points, mask=mask)
    queries = np.asarray(queries, float)
    if queries.ndim != 2 or queries.shape[1] != 2:
        raise InputError(f"expected queries (N, 2) px, got shape {queries.shape}", key="queries")
    if stable is None:
        stable = ~_at(exclude, queries) if exclude is not None else np.zeros(len(queries), bool)
    elif np.ndim(stable) == 2:
        stable = _at(_pixel_mask(stable, (h, w), "stable"), queries)
    stable = np.asarray(stable, bool)
    if stable.shape != (len(queries),):
        raise InputError(
            f"expected stable (N,) = ({len(queries)},) per query or an (H, W) "
            f"mask, got shape {stable.shape}",
            key="stable",
        )
    if options.shift_correction and stable.sum() < 5:
        log.info("track_sequence: %d stable points (< 5): no shift correction", stable.sum())
    named = _named_points(points)
    # queries in the excluded (moving) area: the stable-motion correction's targets
    moving = _at(exclude, queries) & ~stable if exclude is not None else np.zeros_like(stable)
    zone = np.where(stable, "stable", np.where(moving, "moving", "unassigned")).astype(object)
    jobs = batch_jobs(
        images,
        frames,
        Hm,
        h_ok,
        lambda s0: query_groups(queries, [("named", named)], patch=options.patch),
        grid_zone=zone,
        stable=stable,
        options=options,
    )
    tracks = pd.concat([track_batch(job) for job in jobs], ignore_index=True)
    return SequenceTracks(tracks, H, queries, stable, mask, stab_mask, reference)
