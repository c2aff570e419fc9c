"""Stage implementations: each reads upstream artifacts, calls the domain modules and writes
its own artifacts. Signature: ``stage_<name>(ctx) -> (outputs: list[Path], summary: dict)``.

The domain work lives in the modules named by the stages (frames, stabilize, registration,
tracking, georeference, kinematics, validation, export); this module only wires them.
"""
from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pandas as pd

from .camera import Camera
from .errors import InputError
from .io_utils import atomic_write_json, write_parquet

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- shared loaders


def load_frames(ctx) -> pd.DataFrame:
    """Usable frames (ok and selected), ordered by ``frame``."""
    df = pd.read_parquet(ctx.path("frames.parquet"))
    return df[df["frame"] >= 0].sort_values("frame").reset_index(drop=True)


def reference_index(ctx, frames: pd.DataFrame) -> int:
    """Index (into the usable frames) of the reference frame: ``images.reference`` when
    given, else the first frame without a quality flag (fog, blur, dark, overexposed)."""
    ref = ctx.project.images.reference
    if ref is None:
        flags = [c for c in ("fog", "blurred", "dark", "overexposed") if c in frames]
        clean = ~frames[flags].any(axis=1) if flags else pd.Series(True, index=frames.index)
        return int(clean.idxmax()) if clean.any() else 0
    hit = frames.index[frames["stem"] == Path(ref).stem]
    if len(hit) == 0:
        raise InputError(f"reference frame {ref!r} is not among the usable frames",
                         path=ctx.project.path, key="images.reference")
    return int(hit[0])


def image_mask(ctx, ref_rgb: np.ndarray) -> np.ndarray:
    """(H, W) bool usable-area mask of the reference frame: user mask or banner/sky detection."""
    import cv2

    cfg = ctx.project.images
    if cfg.mask is not None:
        m = cv2.imread(str(cfg.mask), cv2.IMREAD_GRAYSCALE)
        if m is None or m.shape != ref_rgb.shape[:2]:
            raise InputError(f"expected a readable mask image of size "
                             f"{ref_rgb.shape[1]}x{ref_rgb.shape[0]}", path=cfg.mask,
                             key="images.mask")
        return m > 127
    from .tracking.queries import default_mask

    return default_mask(ref_rgb, banner_rows=cfg.banner_rows)


def load_camera(ctx) -> tuple[Camera, dict]:
    import json

    p = ctx.path("camera.json")
    return Camera.load_json(p), json.loads(p.read_text())


def load_rendering(ctx):
    if "rendering" not in ctx.cache:
        from .render import Rendering

        ctx.cache["rendering"] = Rendering.load_npz(ctx.path("reference_render.npz"))
    return ctx.cache["rendering"]


def load_zones(ctx):
    """Zone polygons (GeoDataFrame, project CRS) from the config, or None."""
    z = ctx.project.zones
    if z.path is None:
        return None
    from .zones import read_zones

    return read_zones(z.path, project_crs=ctx.project.project.crs, field=z.field, layer=z.layer)


def load_survey(ctx) -> pd.DataFrame | None:
    from .validation import read_survey

    parts = []
    for src in ctx.project.validation.sources():
        parts.append(read_survey(src.path, crs=src.crs, project_crs=ctx.project.project.crs,
                                 columns=src.columns or None, time_format=src.time_format,
                                 dayfirst=src.dayfirst,
                                 timezone=src.timezone or ctx.project.images.timezone,
                                 source=src.source))
    if not parts:
        return None
    return pd.concat(parts, ignore_index=True)


# ----------------------------------------------------------------------------- stages


def stage_frames(ctx):
    from .frames import discover_frames

    bar = ctx.progress(desc="frames", total=None)
    df = discover_frames(ctx.project.images, progress=lambda i, n: bar.update(1))
    bar.close()
    out = ctx.path("frames.parquet")
    write_parquet(df, out)
    skipped = df[(~df["ok"]) & df["selected"] | (df["reason"].str.len() > 0) & ~df["ok"]]
    summary = {
        "n_images": int(len(df)), "n_selected": int(df["selected"].sum()),
        "n_usable": int((df["frame"] >= 0).sum()),
        "skipped": [{"file": Path(p).name, "reason": r}
                    for p, r in zip(skipped["path"], skipped["reason"])],
        "first": str(df.loc[df["frame"] >= 0, "time"].min()),
        "last": str(df.loc[df["frame"] >= 0, "time"].max()),
        "fog_frames": [Path(p).name for p in df.loc[df["fog"], "path"]],
    }
    return [out], summary


def moving_zone_mask(ctx, shape: tuple[int, int]) -> np.ndarray | None:
    """(H, W) bool: reference-frame pixels on moving zones (:func:`zones.moving_pixels` of
    register's reference_render.npz); None without zones. Shape (H, W) must be the
    reference frame's."""
    from .zones import moving_pixels

    zones = load_zones(ctx)
    if zones is None:
        return None
    rendering = load_rendering(ctx)
    if rendering.valid.shape != tuple(shape):
        raise InputError(f"reference rendering is {rendering.valid.shape[1]}x"
                         f"{rendering.valid.shape[0]} px, the reference frame "
                         f"{shape[1]}x{shape[0]}; expected the same (rerun register)",
                         path=ctx.path("reference_render.npz"))
    return moving_pixels(rendering.xyz, zones)


def stage_stabilize(ctx):
    """Homographies of every usable frame to the reference, from the usable area without the
    moving zones (:func:`moving_zone_mask`). Incremental: rows of frames whose file,
    reference frame and mask are unchanged are reused from the previous run."""
    import cv2
    import hashlib
    import json

    from .frames import read_image
    from .io_utils import atomic_write_bytes
    from .pipeline import _file_signature
    from .stabilize import estimate_homographies

    frames = load_frames(ctx)
    ref = reference_index(ctx, frames)
    ref_rgb = read_image(frames.at[ref, "path"])
    mask = image_mask(ctx, ref_rgb)
    image_plane_masks = _image_plane_tracking(ctx)
    moving = None if image_plane_masks else moving_zone_mask(ctx, mask.shape)
    stab_mask = mask if moving is None else mask & ~moving
    if moving is not None and stab_mask.sum() < 0.1 * max(mask.sum(), 1):
        log.warning("stabilize: the moving zones cover %.0f %% of the usable image; the "
                    "homographies rest on the %.0f %% left", 100 * (mask & moving).sum()
                    / max(mask.sum(), 1), 100 * stab_mask.sum() / max(mask.sum(), 1))
    paths = frames["path"].tolist()
    sigs = [json.dumps(_file_signature(Path(p))) for p in paths]
    key = hashlib.sha256((sigs[ref] + hashlib.sha256(np.packbits(stab_mask).tobytes()).hexdigest())
                         .encode()).hexdigest()
    out = ctx.path("stabilize.parquet")
    cached = {}
    if out.exists() and not ctx.force:
        prev = pd.read_parquet(out)
        if "settings_key" in prev and (prev["settings_key"] == key).all():
            cached = {sg: row for sg, row in zip(prev["signature"], prev.to_dict("records"))}
    todo = [i for i, sg in enumerate(sigs) if sg not in cached]
    bar = ctx.progress(desc="stabilize", total=len(todo) + 1 if todo else 0)
    rows = []
    if todo:
        local = [ref] + [i for i in todo if i != ref]

        def load_gray(j):
            bar.update(1)
            return read_image(paths[local[j]], gray=True)

        H = estimate_homographies(load_gray, len(local), 0, mask=stab_mask)
        for rec in H.to_dict("records"):
            i = local[int(rec["frame"])]
            if i in todo:
                rows.append({**rec, "frame": i})
    bar.close()
    for i, sg in enumerate(sigs):
        if sg in cached:
            rows.append({**cached[sg], "frame": i})
    H = pd.DataFrame(rows).sort_values("frame").reset_index(drop=True)
    H["path"] = [paths[i] for i in H["frame"]]
    H["signature"] = [sigs[i] for i in H["frame"]]
    H["settings_key"] = key
    write_parquet(H, out)
    written = []
    for name, m in (("mask.png", mask), ("stabilize_mask.png", stab_mask)):
        ok, buf = cv2.imencode(".png", m.astype(np.uint8) * 255)
        atomic_write_bytes(ctx.path(name), buf.tobytes())
        written.append(ctx.path(name))
    bad = H[~H["ok"].astype(bool)]
    summary = {"reference": frames.at[ref, "stem"], "n_ok": int(H["ok"].sum()),
               "n_failed": int(len(bad)), "n_computed": len(todo), "n_reused": len(sigs) - len(todo),
               "failed": [{"frame": int(f), "reason": r} for f, r in zip(bad["frame"], bad["reason"])],
               "median_rmse_px": float(np.nanmedian(H["rmse_px"])) if len(H) else None,
               "moving_masked_fraction": (float((mask & moving).sum() / max(mask.sum(), 1))
                                          if moving is not None else 0.0),
               "image_plane_masks": image_plane_masks}
    marker = ctx.path(IMAGE_PLANE_MARKER)
    if image_plane_masks:
        summary["note"] = ("moving zones not masked (no geometry to place them in the image): "
                           "fitted on the usable-area mask only" if ctx.project.image_plane else
                           f"the image-plane masks of the earlier run are kept ({marker.name}) "
                           "so that its tracks are reused; the moving zones are not masked")
    return [out] + written + ([marker] if marker.exists() else []), summary


#: in work/: written by an image-plane run (no point cloud); while it is there, stabilize and
#: track keep the image-plane masks after a point cloud is added, so the tracks are reused
IMAGE_PLANE_MARKER = "image_plane.json"


def _image_plane_tracking(ctx) -> bool:
    """Whether stabilisation and the tracking grid use the image-plane masks (the usable-area
    mask only: no moving zones masked, no restriction to rendered pixels). True in
    image-plane mode (and then writes :data:`IMAGE_PLANE_MARKER`), and after it while the
    marker is there: adding a point cloud then keeps the homographies and grid, so every
    finished tracking batch is reused. ``--force`` (or deleting the marker) drops it: the
    stabilisation is then fitted outside the moving zones and everything is tracked again."""
    marker = ctx.path(IMAGE_PLANE_MARKER)
    if ctx.project.image_plane:
        if not marker.exists():
            atomic_write_json(marker, {
                "written": pd.Timestamp.now(tz="UTC").isoformat(),
                "note": "image-plane run: stabilisation on the usable-area mask only, grid "
                        "over it; kept when geometry is added so that the tracks are "
                        "reused. Delete this file (or run --force) to stabilise outside "
                        "the moving zones instead."})
        log.info("stabilize: no geometry, the moving zones are not masked (usable-area mask "
                 "only: banner, sky or images.mask)")
        return True
    if marker.exists():
        if ctx.force:
            marker.unlink()
            return False
        log.info("stabilize: keeping the image-plane masks of the earlier run so that its "
                 "tracks are reused (delete %s or run --force to stabilise outside the moving "
                 "zones)", marker)
        return True
    return False


def approximate_camera(ctx, width: int, height: int) -> Camera:
    c = ctx.project.camera
    pos = np.asarray(c.position, float)
    if c.crs is not None and c.crs != ctx.project.project.crs:
        from .crs import transform_xyz

        pos = transform_xyz(pos[None], c.crs, ctx.project.project.crs)[0]
    cx, cy = c.principal_point if c.principal_point else (None, None)
    return Camera.from_pose(width, height, pos, c.azimuth_deg, c.pitch_deg, c.roll_deg,
                            focal_px=c.focal_pixels(), cx=cx, cy=cy,
                            dist=c.distortion_coefficients)


def given_camera(project, width: int, height: int) -> tuple[Camera, dict]:
    """The known camera of ``[camera] file`` (camera.json: width, height, K, dist, R, C in
    the project CRS, optional quality keys) -> (Camera, the file's other keys). InputError
    naming the file when it is unreadable, not a camera, in another CRS or of another image
    size than the ``width`` x ``height`` px images."""
    import json

    path = project.camera.file
    cam = Camera.load_json(path)
    meta = {k: v for k, v in json.loads(path.read_text()).items() if k not in cam.to_dict()}
    ortho = np.abs(cam.R @ cam.R.T - np.eye(3)).max()
    if not (np.isfinite(cam.K).all() and np.isfinite(cam.R).all() and np.isfinite(cam.C).all()
            and np.isfinite(cam.dist).all()) or ortho > 1e-6 or np.linalg.det(cam.R) < 0:
        raise InputError("expected finite K, dist, C and a rotation matrix R (orthonormal, "
                         "det +1)", path=path, key="camera.file")
    if cam.K[0, 0] <= 0 or cam.K[1, 1] <= 0:
        raise InputError(f"expected positive focal lengths in K, got {cam.K[0, 0]:g}, "
                         f"{cam.K[1, 1]:g}", path=path, key="camera.file")
    if (cam.width, cam.height) != (int(width), int(height)):
        raise InputError(f"the camera is for {cam.width}x{cam.height} px images, the images "
                         f"are {width}x{height} px; expected a camera of the images' size",
                         path=path, key="camera.file")
    crs = meta.get("crs")
    if crs and crs != project.project.crs:
        raise InputError(f"the camera is in {crs}, the project in {project.project.crs}; "
                         "expected a camera in the project CRS", path=path, key="camera.file")
    return cam, meta


def load_pointcloud(ctx):
    """The project's point cloud (LAS/LAZ or DEM + orthophoto) in the project CRS, randomly
    subsampled (seed 0, reproducible) to ``pointcloud.max_points``; the counts go to the log
    and to ``ctx.cache['pointcloud_counts']`` (kept, read)."""
    from .pointcloud import pointcloud_from_dem, read_pointcloud

    pc, crs = ctx.project.pointcloud, ctx.project.project.crs
    if pc.path is not None:
        cloud = read_pointcloud(pc.path, crs=pc.crs, colour=pc.colour, project_crs=crs,
                                max_points=pc.max_points)
    else:
        cloud = pointcloud_from_dem(pc.dem, pc.orthophoto, project_crs=crs,
                                    crs=pc.crs).subsample(pc.max_points, seed=0)
    n_read = cloud.n_source or len(cloud)
    if len(cloud) < n_read:
        log.info("point cloud: %d of %d points kept (pointcloud.max_points = %d, random, "
                 "seed 0)", len(cloud), n_read, pc.max_points)
    ctx.cache["pointcloud_counts"] = (len(cloud), n_read)
    return cloud


def check_camera_in_cloud(camera: Camera, cloud, *, path=None, margin_m: float = 2000.0):
    """InputError when the camera centre lies outside the point cloud's extent (+ a margin of
    ``margin_m`` or 3x the extent's horizontal diagonal, whichever is larger: a webcam often
    stands 1-2 km from the slope its cloud covers; a cloud of another place or CRS is km off)."""
    xmin, ymin, zmin, xmax, ymax, zmax = cloud.bounds
    E, N, _ = camera.C
    margin_m = max(margin_m, 3.0 * float(np.hypot(xmax - xmin, ymax - ymin)))
    if not (xmin - margin_m <= E <= xmax + margin_m and ymin - margin_m <= N <= ymax + margin_m):
        raise InputError(
            f"the camera position ({E:.1f}, {N:.1f}) lies outside the point cloud extent "
            f"E {xmin:.1f}..{xmax:.1f}, N {ymin:.1f}..{ymax:.1f} (+{margin_m:.0f} m); check "
            "camera.position and the point cloud's CRS", path=path, key="camera.position")


def stage_register(ctx):
    from .frames import read_image
    from .registration import register_camera

    if ctx.project.image_plane:
        return [], {"image_plane": True, "note": "no point cloud or DEM: results in image "
                    "coordinates only, registration not run"}
    frames = load_frames(ctx)
    ref = reference_index(ctx, frames)
    image = read_image(frames.at[ref, "path"])
    h, w = image.shape[:2]
    if ctx.project.camera.file is not None:
        return _register_given(ctx, frames, ref, w, h)
    mask = image_mask(ctx, image)
    cloud = load_pointcloud(ctx)
    approx = approximate_camera(ctx, w, h)
    check_camera_in_cloud(approx, cloud, path=ctx.project.path)
    reg = ctx.project.registration
    if reg.gcps is not None:
        approx = _seed_from_gcps(ctx, approx)
    diag = ctx.out / "figures" / "registration"
    # the point cloud is older than the images: matches on moving ground would tilt the pose
    zones = load_zones(ctx)
    moving = (None if zones is None else
              list(zones.loc[zones["zone"].astype(str) != "stable", "geometry"]) or None)
    bar = ctx.progress(desc="register", total=None)

    def on_iteration(k, n, info):
        bar.total = n
        bar.update(1)
        text = (f"iteration {k} of at most {n}: {info['matches']} matches, RMSE "
                f"{info['rmse_px']:.2f} px, held-out {info['heldout_median_px']:.2f} px")
        if hasattr(bar, "set_postfix_str"):
            bar.set_postfix_str(text)
        log.info("register: %s", text)

    try:
        res = register_camera(image, cloud, approx, reg.options(ctx.project.camera.distortion),
                              mask=mask, diag_dir=diag, exclude_polygons=moving,
                              progress=on_iteration)
    finally:
        bar.close()
    cam_path = ctx.path("camera.json")
    az, pitch, roll = approx.angles
    quality = res.quality()
    res.camera.save_json(
        cam_path, rmse_px=float(res.rmse_px), n_inliers=int(res.n_inliers),
        n_matches=int(res.n_matches), distortion_fitted=bool(res.distortion_fitted),
        matcher=reg.matcher, reference_frame=frames.at[ref, "stem"],
        reference_time=str(frames.at[ref, "time"]), crs=ctx.project.project.crs,
        approximate={"C": approx.C.tolist(), "azimuth_deg": az, "pitch_deg": pitch,
                     "roll_deg": roll, "focal_px": approx.focal_px},
        residual_figure="figures/registration/registration_residuals.png", **quality)
    render_path = ctx.path("reference_render.npz")
    res.rendering.save_npz(render_path)
    summary = {"rmse_px": float(res.rmse_px), "n_inliers": int(res.n_inliers),
               "n_matches": int(res.n_matches), "matcher": reg.matcher,
               "focal_px": res.camera.focal_px, "centre": res.camera.C.tolist(),
               "angles_deg": list(res.camera.angles),
               "distortion_fitted": bool(res.distortion_fitted), "n_points_cloud": int(len(cloud.xyz)),
               "n_points_read": int(ctx.cache["pointcloud_counts"][1]), "camera_source": "registered",
               "heldout_px": quality["heldout_px"], "coverage": quality["coverage"],
               "iterations": len(res.iterations), "converged": bool(res.converged),
               "warnings": list(res.warnings)}
    return [cam_path, render_path], summary


def _register_given(ctx, frames, ref, w: int, h: int):
    """The register stage with a known camera (``[camera] file``): no matching; the cloud is
    rendered from the given camera and camera.json is the given camera, marked
    ``source: "given"``."""
    from .render import render

    camera, given_meta = given_camera(ctx.project, w, h)
    cloud = load_pointcloud(ctx)
    check_camera_in_cloud(camera, cloud, path=ctx.project.camera.file)
    rendering = render(cloud, camera)
    if rendering.valid.sum() < 100:
        raise InputError(f"the point cloud is (almost) not visible from the given camera "
                         f"({int(rendering.valid.sum())} rendered pixels); check the camera's "
                         "pose and the point cloud's CRS", path=ctx.project.camera.file,
                         key="camera.file")
    keep = {k: given_meta[k] for k in ("rmse_px", "n_inliers", "distortion_fitted")
            if k in given_meta}
    cam_path = ctx.path("camera.json")
    camera.save_json(cam_path, **keep, source="given",
                     camera_file=str(ctx.project.camera.file), converged=True,
                     reference_frame=frames.at[ref, "stem"],
                     reference_time=str(frames.at[ref, "time"]), crs=ctx.project.project.crs)
    render_path = ctx.path("reference_render.npz")
    rendering.save_npz(render_path)
    log.info("register: the camera was given (%s), not registered", ctx.project.camera.file)
    summary = {"camera_source": "given", "camera_file": str(ctx.project.camera.file),
               "rmse_px": keep.get("rmse_px"), "focal_px": camera.focal_px,
               "centre": camera.C.tolist(), "angles_deg": list(camera.angles),
               "n_points_cloud": int(len(cloud)),
               "n_points_read": int(ctx.cache["pointcloud_counts"][1]),
               "n_rendered_pixels": int(rendering.valid.sum())}
    return [cam_path, render_path], summary


def _seed_from_gcps(ctx, approx: Camera) -> Camera:
    from .crs import transform_xyz
    from .registration import resect

    reg = ctx.project.registration
    g = pd.read_csv(reg.gcps)
    need = ["x_px", "y_px", "E", "N", "H"]
    missing = [c for c in need if c not in g.columns]
    if missing:
        raise InputError(f"missing columns {missing}; expected id, x_px, y_px, E, N, H",
                         path=reg.gcps, key="registration.gcps")
    xyz = g[["E", "N", "H"]].to_numpy(float)
    if reg.gcps_crs and reg.gcps_crs != ctx.project.project.crs:
        xyz = transform_xyz(xyz, reg.gcps_crs, ctx.project.project.crs)
    res = resect(g[["x_px", "y_px"]].to_numpy(float), xyz, approx, width=approx.width,
                 height=approx.height)
    return res.camera


def _survey_queries(ctx, camera: Camera, rendering, survey: pd.DataFrame | None,
                    t_start) -> pd.DataFrame:
    """Survey points visible in the reference frame at ``t_start`` (their position
    interpolated in time between survey epochs) -> DataFrame[name, x, y] (reference px)."""
    if survey is None or survey.empty:
        return pd.DataFrame(columns=["name", "x", "y"])
    from .validation import survey_positions_at

    pos = survey_positions_at(survey, [t_start])
    rows = []
    for pid, E, N, H in zip(pos["point_id"], pos["E"], pos["N"], pos["H"]):
        xyz = np.array([E, N, H], float)
        if not np.isfinite(xyz).all():
            log.warning("survey point %s has no position near %s; not tracked in this batch",
                        pid, t_start)
            continue
        px, depth = camera.project(xyz[None])
        x, y = px[0]
        if not (depth[0] > 0 and camera.in_image(px, margin=4)[0]):
            log.warning("survey point %s is outside the view; not tracked", pid)
            continue
        r = rendering.range_m[int(round(y)), int(round(x))]
        dist = float(np.linalg.norm(xyz - camera.C))
        if np.isfinite(r) and dist > r * 1.05 + 2.0:
            log.warning("survey point %s is hidden behind closer terrain; not tracked", pid)
            continue
        rows.append((str(pid), float(x), float(y)))
    return pd.DataFrame(rows, columns=["name", "x", "y"])


def _named_points(ctx) -> pd.DataFrame:
    p = ctx.project.tracking.points
    if p is None:
        return pd.DataFrame(columns=["name", "x", "y"])
    df = pd.read_csv(p)
    cols = {c.lower(): c for c in df.columns}
    if not {"x", "y"} <= set(cols):
        raise InputError("expected columns id, x, y (reference-frame pixels)", path=p,
                         key="tracking.points")
    ids = df[cols["id"]] if "id" in cols else df.index
    return pd.DataFrame({"name": ids.astype(str), "x": df[cols["x"]].astype(float),
                         "y": df[cols["y"]].astype(float)})


def _grid_zones(ctx, rendering, xy: np.ndarray) -> np.ndarray:
    """Zone label per reference-frame pixel via the rendered XYZ map (or 'unassigned')."""
    zones = load_zones(ctx)
    if zones is None:
        return np.full(len(xy), "unassigned", dtype=object)
    from .zones import assign_zones

    ix = np.clip(np.round(xy[:, 0]).astype(int), 0, rendering.xyz.shape[1] - 1)
    iy = np.clip(np.round(xy[:, 1]).astype(int), 0, rendering.xyz.shape[0] - 1)
    p = rendering.xyz[iy, ix]
    return np.asarray(assign_zones(p[:, 0], p[:, 1], zones), dtype=object)


def _stable_queries(ctx, rendering, mask: np.ndarray, n_per_zone: int) -> np.ndarray:
    """Extra queries inside each stable polygon (seen through the reference rendering and
    the usable ``mask``), about ``n_per_zone`` each (:func:`tracking.zone_queries`) ->
    (M, 2) reference px; none without zones or with ``n_per_zone = 0``."""
    from .tracking import zone_queries
    from .zones import zone_pixel_masks

    zones = load_zones(ctx) if rendering is not None else None  # image-plane: no zones
    if zones is None or n_per_zone == 0:
        return np.zeros((0, 2))
    return zone_queries(zone_pixel_masks(rendering.xyz, zones), n_per_zone, usable=mask)


def stage_track(ctx):
    from .execution import auto_threads, map_batches
    from .tracking import grid_queries
    from .tracking_stage import _tracker, batch_jobs, query_groups, relabel_rows, track_batch

    cfg = ctx.project.tracking
    frames = load_frames(ctx)
    H = pd.read_parquet(ctx.path("stabilize.parquet")).sort_values("frame").reset_index(drop=True)
    Hm = H[[f"h{i}{j}" for i in range(3) for j in range(3)]].to_numpy(float).reshape(-1, 3, 3)
    h_ok = H["ok"].to_numpy(bool)
    import cv2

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
    named = _named_points(ctx)
    options = {}
    if cfg.method == "pips2":
        options = {"checkpoint": cfg.checkpoint, "device": cfg.device}
    tracker = _tracker(cfg.method, options)  # fail early on a bad method/checkpoint; reused
    compute = ctx.project.compute
    threads = 1
    if getattr(tracker, "thread_safe", False):
        threads = compute.threads or auto_threads(compute.workers)

    def groups_at(s0):
        sq = (_survey_queries(ctx, camera, rendering, survey, frames.at[s0, "time"])
              if not image_plane else pd.DataFrame(columns=["name", "x", "y"]))
        # the groups that need the geometry to be placed ("stable", "survey") come last: see
        # _batch_plan
        return query_groups(grid, [("named", named), ("stable", stable_extra), ("survey", sq)],
                            patch=cfg.patch)

    jobs = batch_jobs(frames["path"].tolist(), frames, Hm, h_ok, groups_at,
                      grid_zone=grid_zone, stable=stable, batch_frames=cfg.batch_frames,
                      overlap=cfg.batch_overlap, method=cfg.method, options=options,
                      patch=cfg.patch, shift_correction=cfg.shift_correction)
    # incremental: a batch whose inputs are unchanged is read back from work/batches/
    cache = ctx.work / "batches"
    plans = [_batch_plan(job, cache, ctx.force) for job in jobs]
    todo = {}                                     # key -> job, each computed once
    for plan in plans:
        for key, job, _ in plan:
            if (ctx.force or not (cache / f"{key}.parquet").exists()) and key not in todo:
                todo[key] = job
    bar = ctx.progress(desc="track", total=len(todo))
    computed = map_batches(track_batch, list(todo.values()), scheduler=compute.scheduler,
                           workers=compute.workers, threads=threads,
                           progress=lambda d, n: bar.update(1))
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
        parts.append(relabel_rows(pd.concat(pieces, ignore_index=True), job.grid_zone,
                                  job.stable, shift_correction=job.shift_correction))
    used = {cache / f"{key}.parquet" for plan in plans for key, _, _ in plan}
    for stale in set(cache.glob("*.parquet")) - used:
        stale.unlink()
    tracks = pd.concat(parts, ignore_index=True)
    out = ctx.path("tracks.parquet")
    write_parquet(tracks, out)
    from .tracking import FLAG_LOST

    g = tracks[tracks["kind"] == "grid"]
    # tracked = a position (observed or interpolated) in every frame of the batch
    present = np.isfinite(g["x"]) & ((g["flags"] & FLAG_LOST) == 0)
    per_track = present.groupby(g["track_id"]).all()
    surveyed = tracks.loc[tracks["kind"] == "survey", "name"]
    summary = {"n_batches": len(jobs), "n_grid_points": int(len(grid)),
               "n_tracks": int(tracks["track_id"].nunique()),
               "fraction_tracked_through_batch": float(per_track.mean()) if len(per_track) else 0.0,
               "method": cfg.method, "n_survey_points": int(surveyed.nunique()),
               "n_stable_grid_points": int(stable.sum()),
               "n_stable_extra_points": int(len(stable_extra)),
               "n_batches_computed": n_grid_computed,
               "n_batches_reused": len(jobs) - n_grid_computed,
               "n_placed_parts_computed": len(todo) - n_grid_computed,
               "image_plane": image_plane}
    if image_plane:
        summary["note"] = "image-plane mode: pixel tracks only, zones and survey not placed"
    return [out], summary


#: query groups placed through the geometry (the reference rendering): tracked after the
#: grid and named points, so that a batch tracked without them (an image-plane run to which a
#: point cloud was added) is completed rather than recomputed
GEOMETRY_KINDS = ("stable", "survey")


def _batch_plan(job, cache: Path, force: bool) -> list:
    """How one batch's rows are got: [(cache key, job, track-id offset)]. Normally the batch
    itself; when only its grid and named points are cached (tracked before the stable-zone
    and survey points could be placed: an image-plane run to which a point cloud was added),
    that part plus a job for the :data:`GEOMETRY_KINDS` groups alone (their track ids
    shifted to where the whole batch puts them; :func:`tracking_stage.relabel_rows` refits
    the shift correction over both)."""
    import dataclasses

    key = _batch_key(job)
    kinds = [k for k, _, _ in job.groups]
    if force or not set(kinds) & set(GEOMETRY_KINDS) or (cache / f"{key}.parquet").exists():
        return [(key, job, 0)]
    base = dataclasses.replace(job, groups=[g for g in job.groups if g[0] not in GEOMETRY_KINDS])
    base_key = _batch_key(base)
    if not (cache / f"{base_key}.parquet").exists():
        return [(key, job, 0)]
    placed = dataclasses.replace(
        job, groups=[("grid", [], np.zeros((0, 2)))] + [g for g in job.groups
                                                       if g[0] in GEOMETRY_KINDS],
        grid_zone=np.empty(0, dtype=object), stable=np.zeros(0, bool))
    offset = sum(len(q) for k, _, q in job.groups if k not in GEOMETRY_KINDS)
    return [(base_key, base, 0), (_batch_key(placed), placed, offset)]


def _batch_key(job) -> str:
    """Hash of everything a tracking batch's tracked positions depend on (files,
    homographies, queries, tracker settings and algorithm version, the rows' rules, software
    version); not the zones, which :func:`tracking_stage.relabel_rows` applies afterwards."""
    import hashlib
    import json

    from . import __version__
    from .pipeline import _file_signature
    from .tracking_stage import ROWS_VERSION, _tracker

    h = hashlib.sha256()
    h.update(json.dumps({
        "version": __version__, "rows_version": ROWS_VERSION, "index": job.index,
        "method": job.method,
        "tracker_version": getattr(_tracker(job.method, job.options), "version", ""),
        "options": repr(sorted(job.options.items())), "patch": job.patch,
        "shift": job.shift_correction,
        "files": [_file_signature(Path(p)) for p in job.paths],
        "frames": job.frames["frame"].tolist(),
        "times": [str(t) for t in job.frames["time"]],
        "kinds": [(k, list(map(str, names))) for k, names, _ in job.groups],
    }, sort_keys=True, default=str).encode())
    for arr in [job.H, job.h_ok] + [q for _, _, q in job.groups]:
        h.update(np.ascontiguousarray(arr).tobytes())
    # not the zones (grid_zone, stable): relabel_rows applies them to the cached rows, so a
    # batch stays valid when the zones, or the geometry that places them, change
    return h.hexdigest()[:32]


def _dilate(mask: np.ndarray, r: int = 3) -> np.ndarray:
    import cv2

    return cv2.dilate(mask.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0


def stage_georeference(ctx):
    from .georeference import backproject_tracks

    if ctx.project.image_plane:
        return [], {"image_plane": True, "note": "image-plane mode: nothing to back-project"}
    tracks = pd.read_parquet(ctx.path("tracks.parquet"))
    camera, meta = load_camera(ctx)
    t3 = backproject_tracks(tracks, camera, load_rendering(ctx),
                            max_reprojection_px=ctx.project.registration.max_reprojection_px,
                            rmse_px=float(meta.get("rmse_px", 0.0)))
    out = ctx.path("tracks3d.parquet")
    write_parquet(t3, out)
    summary = {"n_points": int(len(t3)), "n_valid": int(t3["valid"].sum()),
               "median_range_m": float(np.nanmedian(t3["range_m"])) if len(t3) else None,
               "median_sigma_m": float(np.nanmedian(t3["sigma_m"])) if len(t3) else None}
    return [out], summary


def stage_kinematics(ctx):
    from .kinematics import compute_velocities

    if ctx.project.image_plane:
        return _pixel_kinematics(ctx)
    t3 = pd.read_parquet(ctx.path("tracks3d.parquet"))
    zones = load_zones(ctx)
    k = ctx.project.kinematics
    outputs = []
    camera, meta = load_camera(ctx)
    kin = compute_velocities(t3, zones, lod_rule=k.lod_rule, lod_k=k.lod_k,
                             outlier_rule=k.outlier_rule,
                             zones_path=ctx.project.zones.path, focal_px=camera.focal_px,
                             rmse_px=float(meta.get("rmse_px", 0.0)),
                             max_reprojection_px=ctx.project.registration.max_reprojection_px,
                             lod_ground=k.lod_ground)
    derived = zones is None
    if kin.zones is not None and (derived or kin.settings.get("lod_zone_source") == "derived"):
        from .zones import write_zones

        zp = ctx.out / "zones_derived.gpkg"
        write_zones(zp, kin.zones)
        outputs.append(zp)
    for name, df in (("velocities", kin.velocities), ("lod", kin.lod),
                     ("track_summary", kin.track_summary),
                     ("accuracy", kin.accuracy if kin.accuracy is not None else pd.DataFrame())):
        p = ctx.path(f"{name}.parquet")
        write_parquet(df, p)
        outputs.append(p)
    atomic_write_json(ctx.path("kinematics.json"), {"settings": kin.settings,
                                                   "zones_derived": derived})
    outputs.append(ctx.path("kinematics.json"))
    v = kin.velocities
    med = v[(v["zone"] == "moving") & (v["kind"] == "grid") & ~v.get("outlier", False)]
    lod_all = kin.lod[(kin.lod["interval"] == "all")]
    summary = {"n_velocities": int(len(v)),
               "median_moving_v3d_m_per_day": float(med["v3d_m_per_day"].median()) if len(med) else None,
               "lod_m_per_day": float(lod_all["lod_m_per_day"].iloc[0]) if len(lod_all) else None,
               "lod_rule": k.lod_rule, "zones_derived": derived,
               "fraction_above_lod_moving": float(med["above_lod"].mean()) if len(med) else None}
    return outputs, summary


def stage_validate(ctx):
    from .validation import validate

    if ctx.project.image_plane:
        return [], {"n_points": 0, "image_plane": True,
                    "note": "image-plane mode: survey points cannot be placed in the image"}
    survey = load_survey(ctx)
    t3 = pd.read_parquet(ctx.path("tracks3d.parquet"))
    lod = pd.read_parquet(ctx.path("lod.parquet"))
    lod_all = lod.loc[lod["interval"] == "all", "lod_m_per_day"]
    out = ctx.path("validation.parquet")
    ref_out, ref_summary = _reference_comparison(ctx)
    if survey is None:
        write_parquet(pd.DataFrame(), out)
        return [out, ref_out], {"n_points": 0, **ref_summary}
    s = t3[(t3["kind"] == "survey") & t3["valid"]]
    traj = pd.DataFrame({"point_id": s["name"].astype(str), "time": s["time"], "E": s["E"],
                         "N": s["N"], "H": s["H"], "batch": s["batch"]})
    survey = survey.assign(point_id=survey["point_id"].astype(str))
    val = validate(survey, traj, lod_m_per_day=float(lod_all.iloc[0]) if len(lod_all) else 0.0,
                   tolerance_days=ctx.project.validation.tolerance_days,
                   match=ctx.project.validation.match)
    write_parquet(val, out)
    write_parquet(survey, ctx.path("survey.parquet"))
    mae = val[val["point_id"] == "MAE"]
    summary = {"n_points": int((val["point_id"] != "MAE").sum()),
               "mae_diff_total_m": float(mae["diff_total_m"].iloc[0]) if len(mae) else None,
               "mae_direction_deg": float(mae["diff_direction_deg"].iloc[0]) if len(mae) else None,
               **ref_summary}
    return [out, ctx.path("survey.parquet"), ref_out], summary


def _reference_comparison(ctx) -> tuple[Path, dict]:
    """Velocity-only reference series ([[validation.reference]]) vs the image velocities ->
    work/reference_comparison.parquet (empty without series) and summary numbers."""
    from .reference_series import Selection, compare_reference, read_reference_series

    cfg = ctx.project.validation
    parts = []
    vel = pd.read_parquet(ctx.path("velocities.parquet")) if cfg.reference else None
    for i, ref in enumerate(cfg.reference):
        key = f"validation.reference[{i}]"
        series = read_reference_series(ref.path, columns=ref.columns or None,
                                       time_format=ref.time_format, dayfirst=ref.dayfirst,
                                       timezone=ref.timezone or ctx.project.images.timezone,
                                       units=ref.units, name=ref.name, key=key)
        sel = (Selection(position=ref.position, radius_m=ref.radius_m) if ref.position
               else Selection(zone=ref.zone) if ref.zone else None)
        parts.append(compare_reference(series, vel, selection=sel, component=ref.component,
                                       tolerance_days=cfg.tolerance_days, path=ref.path,
                                       key=key))
    table = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()
    p = ctx.path("reference_comparison.parquet")
    write_parquet(table, p)
    if table.empty:
        return p, {}
    d = table["diff_m_per_day"].to_numpy(float)
    return p, {"n_reference_intervals": int(np.isfinite(d).sum()),
               "reference_mae_m_per_day": float(np.nanmean(np.abs(d))) if np.isfinite(d).any()
               else None}


def stage_export(ctx):
    from . import __version__
    from .export import figures, gpkg, laz, rasters, report, tables

    if ctx.project.image_plane:
        return _export_image_plane(ctx)
    p = ctx.project
    out = ctx.out
    t3 = pd.read_parquet(ctx.path("tracks3d.parquet"))
    vel = pd.read_parquet(ctx.path("velocities.parquet"))
    lod = pd.read_parquet(ctx.path("lod.parquet"))
    val = pd.read_parquet(ctx.path("validation.parquet"))
    camera, cam_meta = load_camera(ctx)
    import json

    kin_meta = json.loads(ctx.path("kinematics.json").read_text())
    zones = load_zones(ctx)
    if zones is None and (out / "zones_derived.gpkg").exists():
        from .zones import read_zones

        zones = read_zones(out / "zones_derived.gpkg", project_crs=p.project.crs)
    from .pipeline import run_summary

    states = {k: v for k, v in run_summary(p).items() if k != "export"}  # not a stale own state
    metadata = {"software": f"timelapse-velocity {__version__}", "project": p.project.name,
                "crs": p.project.crs, "vertical_crs": p.project.vertical_crs,
                "lod_rule": p.kinematics.lod_rule, "tracker": p.tracking.method,
                "registration_rmse_px": cam_meta.get("rmse_px"),
                "matcher": cam_meta.get("matcher"), "camera_source": _camera_source(cam_meta),
                "settings": kin_meta.get("settings"),
                "zones_derived": kin_meta.get("zones_derived", False)}
    outputs = []
    gp = out / "velocities.gpkg"
    gpkg.write_gpkg(gp, vel, t3, lod, val, crs=p.project.crs, metadata=metadata, zones=zones)
    outputs.append(gp)
    pg_summary = None
    if p.export.postgis:
        from .export import postgis

        res = postgis.write_postgis(p.export.postgis, vel, t3, lod, val, crs=p.project.crs,
                                    metadata=metadata, zones=zones,
                                    schema=p.export.postgis_schema)
        pg_summary = {"schema": res.schema, "srid": res.srid, "rows": res.rows,
                      "styles": res.styles, "note": res.note}
    if p.export.monthly_rasters:
        outputs += rasters.write_monthly_rasters(out / "rasters", vel,
                                                 resolution_m=p.export.raster_resolution_m,
                                                 crs=p.project.crs)
    vp = out / "validation.csv"
    tables.write_validation_csv(vp, val)
    outputs.append(vp)
    ref = _read_reference_comparison(ctx)
    rcp = out / "reference_comparison.csv"
    if len(ref):
        tables.write_csv(rcp, ref)
        outputs.append(rcp)
    else:
        rcp.unlink(missing_ok=True)     # a series removed from project.toml
    zp = out / "zone_weekly_summary.csv"
    tables.write_csv(zp, tables.zone_weekly_summary(vel))
    outputs.append(zp)
    cp = out / "camera.json"
    camera.save_json(cp, **{k: v for k, v in cam_meta.items() if k not in camera.to_dict()})
    outputs.append(cp)
    if p.export.laz:
        lp = out / "tracks3d.laz"
        laz.write_tracks_laz(lp, t3, vel, crs=p.project.crs)
        outputs.append(lp)
    if p.export.text_tracks:
        outputs += _write_text_tracks(ctx, t3)
    figs = []
    if p.export.figures:
        figs = _figures(ctx, vel, lod, t3, zones)
        outputs += figs
    if p.export.report:
        summary = _report_summary(states, cam_meta, lod, val)
        summary["crs_operations"] = _crs_operations(p)
        acc = pd.read_parquet(ctx.path("accuracy.parquet"))
        rp = report.write_report(out, summary=summary, figures=figs,
                                 tables={"Level of detection": lod,
                                         "Theoretical accuracy": acc,
                                         "Validation": val,
                                         **({"Reference series": ref} if len(ref) else {})})
        outputs.append(Path(rp))
    summary = {"n_outputs": len(outputs)}
    if pg_summary is not None:
        summary["postgis"] = pg_summary
    return outputs, summary


def _read_reference_comparison(ctx) -> pd.DataFrame:
    """The validate stage's reference series comparison (empty when none)."""
    p = ctx.path("reference_comparison.parquet")
    return pd.read_parquet(p) if p.exists() else pd.DataFrame()


def _pixel_kinematics(ctx):
    """Kinematics without geometry: per-interval image velocities (px/day) of the tracks."""
    from .image_plane import pixel_velocities

    pv = pixel_velocities(pd.read_parquet(ctx.path("tracks.parquet")))
    out = ctx.path("pixel_velocities.parquet")
    write_parquet(pv, out)
    g = pv[pv["kind"] == "grid"]
    summary = {"image_plane": True, "n_velocities": int(len(pv)),
               "median_grid_v_px_per_day": float(g["v_px_per_day"].median()) if len(g) else None,
               "p95_grid_v_px_per_day": (float(g["v_px_per_day"].quantile(0.95))
                                         if len(g) else None)}
    return [out], summary


def _export_image_plane(ctx):
    """Export of an image-plane run: the px/day table (CSV, Parquet), monthly image-plane
    rasters, text tracks, figures and the report."""
    from .export import figures, report, tables
    from .export.image_plane import pixel_velocity_map, write_pixel_rasters
    from .frames import read_image
    from .pipeline import run_summary

    p, out = ctx.project, ctx.out
    pv = pd.read_parquet(ctx.path("pixel_velocities.parquet"))
    tracks = pd.read_parquet(ctx.path("tracks.parquet"))
    outputs = [tables.write_csv(out / "pixel_velocities.csv", pv)]
    write_parquet(pv, out / "pixel_velocities.parquet")
    outputs.append(out / "pixel_velocities.parquet")
    frames = load_frames(ctx)
    ref_img = read_image(frames.at[reference_index(ctx, frames), "path"])
    h, w = ref_img.shape[:2]
    if p.export.monthly_rasters:
        outputs += write_pixel_rasters(out / "rasters_image", pv, w, h)
    if p.export.text_tracks:
        outputs += _write_text_tracks(ctx, tracks)
    figs = []
    if p.export.figures:
        folder = out / "figures"
        for fn, path, kw in (
                (pixel_velocity_map, folder / "pixel_velocity_map.png",
                 dict(image=ref_img, velocities=pv[pv["kind"] == "grid"])),
                (figures.track_quicklook, folder / "tracks_quicklook.png",
                 dict(image=ref_img, tracks=tracks[tracks["kind"] == "grid"]))):
            try:
                figs.append(fn(path, **kw))
            except Exception as exc:  # a figure must never lose the run's numbers
                log.warning("figure %s not written: %s", path.name, exc)
        outputs += figs
    states = {k: v for k, v in run_summary(p).items() if k != "export"}
    if p.export.report:
        fr, kin = states.get("frames", {}), states.get("kinematics", {})
        summary = {"project": p.project.name,
                   "mode": "image plane (no point cloud): results in reference-frame pixels "
                           "per day; add [pointcloud] for metres, the tracks are reused",
                   "frames_usable": fr.get("n_usable"), "frames_skipped": fr.get("skipped", []),
                   "median_grid_v_px_per_day": kin.get("median_grid_v_px_per_day"),
                   "stages": states}
        g = pv[pv["kind"] == "grid"]
        per_interval = (g.groupby(["t_start", "t_end"])["v_px_per_day"]
                        .agg(["median", "count"]).reset_index()
                        .rename(columns={"median": "median_v_px_per_day",
                                         "count": "n_intervals"}))
        outputs.append(Path(report.write_report(out, summary=summary, figures=figs, tables={
            "Image velocity per interval (grid, px/day)": per_interval})))
    return outputs, {"n_outputs": len(outputs), "image_plane": True}


def _write_text_tracks(ctx, t3) -> list[Path]:
    """The original workflow's per-frame text files: ``<stem>_raw_points<k>.txt``."""
    from .io_utils import atomic_write_text

    frames = load_frames(ctx).set_index("frame")
    folder = ctx.out / "tracks_txt"
    outs = []
    g = t3[t3["kind"] == "grid"]
    for b, gb in g.groupby("batch"):
        fr = sorted(gb["frame"].unique())
        stem = frames.at[fr[0], "stem"]
        for k, f in enumerate(fr, start=1):
            rows = gb[gb["frame"] == f].sort_values("point_index")
            text = "".join(f"{x:.18e} {y:.18e}\n" for x, y in zip(rows["x_raw"], rows["y_raw"]))
            path = folder / f"{stem}_raw_points{k}.txt"
            atomic_write_text(path, text)
            outs.append(path)
    return outs


def _figures(ctx, vel, lod, t3, zones) -> list[Path]:
    from .export import figures
    from .frames import read_image

    folder = ctx.out / "figures"
    frames = load_frames(ctx)
    ref_img = read_image(frames.at[reference_index(ctx, frames), "path"])
    outs = []
    survey_series = None
    sp = ctx.path("survey.parquet")
    if sp.exists():
        from .validation import velocity_series

        survey_series = velocity_series(pd.read_parquet(sp))
    jobs = [
        (figures.velocity_map, folder / "velocity_map.png", dict(velocities=vel, zones=zones)),
        (figures.velocity_timeseries, folder / "velocity_timeseries.png",
         dict(velocities=vel, survey_series=survey_series)),
        (figures.stable_vs_moving, folder / "stable_vs_moving.png", dict(velocities=vel, lod=lod)),
        (figures.track_quicklook, folder / "tracks_quicklook.png",
         dict(image=ref_img, tracks=t3[t3["kind"] == "grid"])),
    ]
    ref = _read_reference_comparison(ctx)
    if len(ref):
        jobs.append((figures.reference_comparison, folder / "reference_comparison.png",
                     dict(comparison=ref)))
    else:
        (folder / "reference_comparison.png").unlink(missing_ok=True)
    for fn, path, kw in jobs:
        try:
            fn(path, **kw)
            outs.append(path)
        except Exception as exc:  # a figure must never lose the run's numbers
            log.warning("figure %s not written: %s", path.name, exc)
    diag = ctx.out / "figures" / "registration"
    if diag.is_dir():
        outs += sorted(diag.glob("*.png"))
    return outs


def _crs_operations(project) -> list[dict]:
    """How each input CRS was transformed into the project CRS (grid used, accuracy)."""
    from .crs import describe_transforms

    srcs = [project.pointcloud.crs, project.camera.crs, project.registration.gcps_crs]
    srcs += [s.crs for s in project.validation.sources()]
    try:
        import laspy

        if project.pointcloud.path is not None:
            with laspy.open(str(project.pointcloud.path)) as f:
                c = f.header.parse_crs()
            if c is not None:
                srcs.append(c.to_string())
    except Exception:  # the header was read by the register stage already; best effort here
        pass
    return describe_transforms([s for s in srcs if s], project.project.crs)


def _camera_source(cam_meta: dict) -> str:
    """How the reference camera came about, in words for the report and metadata."""
    if cam_meta.get("source") == "given":
        return f"given ({Path(cam_meta.get('camera_file', 'camera.json')).name}), not registered"
    return "registered"


def camera_quality_summary(cam_meta: dict) -> dict:
    """The report's camera-quality section from camera.json's keys: held-out reprojection
    error, coverage, parameter sigmas, iterations, convergence, warnings (none when
    camera.json predates these keys)."""
    if "heldout_px" not in cam_meta:
        return {}
    h = cam_meta.get("heldout_px") or {}
    sig = cam_meta.get("sigmas") or {}
    its = cam_meta.get("iterations") or []
    return {
        "held-out reprojection median / p95 (px)": f"{_num(h.get('median'))} / {_num(h.get('p95'))}",
        "match coverage (share of 8x6 image cells)": _num(cam_meta.get("coverage")),
        "sigma rotation (deg), centre (m), focal (px), principal point (px)":
            ", ".join(_num(sig.get(k)) for k in ("rotation_deg", "centre_m", "focal_px",
                                                 "principal_point_px")),
        "iterations (kept)": f"{len(its)} ({cam_meta.get('best_iteration')})",
        "converged": bool(cam_meta.get("converged")),
        "warnings": list(cam_meta.get("warnings") or []) or "none",
        "residual map": cam_meta.get("residual_figure", "n/a"),
    }


def _num(v) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.3g}"


def _report_summary(states, cam_meta, lod, val) -> dict:
    fr = states.get("frames", {})
    kin = states.get("kinematics", {})
    return {
        "camera_source": _camera_source(cam_meta),
        "registration_rmse_px": cam_meta.get("rmse_px"),
        "registration_inliers": cam_meta.get("n_inliers"),
        "matcher": cam_meta.get("matcher"),
        "distortion_fitted": cam_meta.get("distortion_fitted"),
        "camera_quality": camera_quality_summary(cam_meta),
        "frames_usable": fr.get("n_usable"), "frames_skipped": fr.get("skipped", []),
        "median_moving_v3d_m_per_day": kin.get("median_moving_v3d_m_per_day"),
        "lod_m_per_day": kin.get("lod_m_per_day"), "lod_rule": kin.get("lod_rule"),
        "zones_derived": kin.get("zones_derived"),
        "validation_mae_m": states.get("validate", {}).get("mae_diff_total_m"),
        "stages": {k: v for k, v in states.items()},
    }
