"""track: the grid, named, stable-zone and survey points tracked through the stabilised
frames in batches -> work/tracks.parquet (reference-frame pixels). Incremental: unchanged
batches are read back from work/batches/ (:mod:`..batch_cache`)."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd

from ...execution import auto_threads, map_batches
from ...io_utils import write_parquet
from ...tracking import FLAG_LOST, grid_queries, zone_queries
from ...tracking.queries import read_named_points
from ...tracking_stage import (
    SequenceOptions,
    _tracker,
    batch_jobs,
    query_groups,
    relabel_rows,
    track_batch,
)
from ...validation import visible_survey_points
from ...zones import zone_pixel_masks, zones_at_pixels
from ..artifacts import IMAGE_PLANE_MARKER, load_camera, load_frames, load_rendering
from ..batch_cache import batch_plan
from ..inputs import load_survey, load_zones
from ..stage import Stage


def run(ctx):
    cfg = ctx.project.tracking
    frames = load_frames(ctx)
    H = pd.read_parquet(ctx.path("stabilize.parquet")).sort_values("frame").reset_index(drop=True)
    Hm = H[[f"h{i}{j}" for i in range(3) for j in range(3)]].to_numpy(float).reshape(-1, 3, 3)
    h_ok = H["ok"].to_numpy(bool)
    mask = cv2.imread(str(ctx.path("mask.png")), cv2.IMREAD_GRAYSCALE) > 127
    image_plane = ctx.project.image_plane
    if image_plane:  # no camera, no rendering: the grid over the usable area, no zones
        camera = rendering = survey = None
        grid = grid_queries(mask.shape[1], mask.shape[0], cfg.grid_points, mask=mask)
        grid_zone = np.full(len(grid), "unassigned", dtype=object)
    else:
        camera, _ = load_camera(ctx)
        rendering = load_rendering(ctx)
        if not ctx.path(IMAGE_PLANE_MARKER).exists():  # else: the image-plane run's grid
            mask &= rendering.valid | _dilate(rendering.valid)
        grid = grid_queries(camera.width, camera.height, cfg.grid_points, mask=mask)
        grid_zone = _grid_zones(ctx, rendering, grid)
        survey = load_survey(ctx)
    stable = grid_zone == "stable"
    stable_extra = _stable_queries(ctx, rendering, mask, cfg.stable_points)
    named = read_named_points(cfg.points)
    options = cfg.tracker_options()
    tracker = _tracker(cfg.method, options)  # fail early on a bad method/checkpoint; reused
    compute = ctx.project.compute
    threads = 1
    if getattr(tracker, "thread_safe", False):
        threads = compute.threads or auto_threads(compute.workers)

    def groups_at(s0):
        sq = (
            visible_survey_points(survey, camera, rendering, frames.at[s0, "time"])
            if not image_plane
            else pd.DataFrame(columns=["name", "x", "y"])
        )
        # the groups that need the geometry to be placed ("stable", "survey") come last: see
        # batch_cache.batch_plan
        return query_groups(
            grid, [("named", named), ("stable", stable_extra), ("survey", sq)], patch=cfg.patch
        )

    jobs = batch_jobs(
        frames["path"].tolist(),
        frames,
        Hm,
        h_ok,
        groups_at,
        grid_zone=grid_zone,
        stable=stable,
        options=SequenceOptions.from_tracking(cfg),
    )
    # incremental: a batch whose inputs are unchanged is read back from work/batches/
    cache = ctx.work / "batches"
    plans = [batch_plan(job, cache, ctx.force) for job in jobs]
    todo = {}  # key -> job, each computed once
    for plan in plans:
        for key, job, _ in plan:
            if (ctx.force or not (cache / f"{key}.parquet").exists()) and key not in todo:
                todo[key] = job
    bar = ctx.progress(desc="track", total=len(todo))
    computed = map_batches(
        track_batch,
        list(todo.values()),
        scheduler=compute.scheduler,
        workers=compute.workers,
        threads=threads,
        progress=lambda d, n: bar.update(1),
    )
    bar.close()
    for key, part in zip(todo, computed):
        write_parquet(part, cache / f"{key}.parquet")
    placed_parts = {plan[1][0] for plan in plans if len(plan) == 2}
    n_grid_computed = len(set(todo) - placed_parts)
    parts = []
    for job, plan in zip(jobs, plans):
        pieces = []
        for key, _, id_offset in plan:
            piece = pd.read_parquet(cache / f"{key}.parquet")
            piece["track_id"] += id_offset
            pieces.append(piece)
        parts.append(
            relabel_rows(
                pd.concat(pieces, ignore_index=True),
                job.grid_zone,
                job.stable,
                job,
            )
        )
    used = {cache / f"{key}.parquet" for plan in plans for key, _, _ in plan}
    for stale in set(cache.glob("*.parquet")) - used:
        stale.unlink()
    tracks = pd.concat(parts, ignore_index=True)
    out = ctx.path("tracks.parquet")
    write_parquet(tracks, out)

    g = tracks[tracks["kind"] == "grid"]
    # tracked = a position (observed or interpolated) in every frame of the batch
    present = np.isfinite(g["x"]) & ((g["flags"] & FLAG_LOST) == 0)
    per_track = present.groupby(g["track_id"]).all()
    surveyed = tracks.loc[tracks["kind"] == "survey", "name"]
    summary = {
        "n_batches": len(jobs),
        "n_grid_points": int(len(grid)),
        "n_tracks": int(tracks["track_id"].nunique()),
        "fraction_tracked_through_batch": float(per_track.mean()) if len(per_track) else 0.0,
        "method": cfg.method,
        "n_survey_points": int(surveyed.nunique()),
        "n_stable_grid_points": int(stable.sum()),
        "n_stable_extra_points": int(len(stable_extra)),
        "n_batches_computed": n_grid_computed,
        "n_batches_reused": len(jobs) - n_grid_computed,
        "n_placed_parts_computed": len(todo) - n_grid_computed,
        "image_plane": image_plane,
    }
    if image_plane:
        summary["note"] = "image-plane mode: pixel tracks only, zones and survey not placed"
    return [out], summary


def _grid_zones(ctx, rendering, xy: np.ndarray) -> np.ndarray:
    """Zone label per reference-frame pixel via the rendered XYZ map (or 'unassigned')."""
    zones = load_zones(ctx)
    if zones is None:
        return np.full(len(xy), "unassigned", dtype=object)

    return zones_at_pixels(rendering.xyz, xy, zones)


def _stable_queries(ctx, rendering, mask: np.ndarray, n_per_zone: int) -> np.ndarray:
    """Extra queries inside each stable polygon (seen through the reference rendering and
    the usable ``mask``), about ``n_per_zone`` each (:func:`tracking.zone_queries`) ->
    (M, 2) reference px; none without zones or with ``n_per_zone = 0``."""
    zones = load_zones(ctx) if rendering is not None else None  # image-plane: no zones
    if zones is None or n_per_zone == 0:
        return np.zeros((0, 2))
    return zone_queries(zone_pixel_masks(rendering.xyz, zones), n_per_zone, usable=mask)


def _dilate(mask: np.ndarray, r: int = 3) -> np.ndarray:
    return cv2.dilate(mask.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0


def input_files(project) -> list:
    """Named points, zones, the tracker checkpoint and the survey files (survey points are
    tracked)."""
    return [project.tracking.points, project.zones.path, project.tracking.checkpoint] + [
        s.path for s in project.validation.sources()
    ]


STAGE = Stage(
    "track",
    run,
    sections=("tracking", "zones", "validation"),
    upstream=("frames", "stabilize", "register"),
    inputs=input_files,
    ignore=("validation.reference",),
)  # reference series: read by validate only
