"""register: the reference camera (work/camera.json) and the point cloud rendered from it
(work/reference_render.npz), by matching the reference frame to the cloud, or from a known
camera file. Nothing in image-plane mode (no point cloud)."""

from __future__ import annotations

import logging
from pathlib import Path

from ...camera_config import approximate_camera, given_camera
from ...errors import InputError
from ...execution import in_background
from ...frames import read_image
from ...gcps import camera_from_gcps
from ...pointcloud import check_camera_in_cloud
from ...registration import image_features, register_camera
from ...render import render
from ..artifacts import load_frames, reference_index
from ..inputs import image_mask, load_pointcloud, load_zones
from ..stage import Stage
from ..state import content_hash, file_signature

log = logging.getLogger(__name__)


def run(ctx):
    if ctx.project.image_plane:
        return [], {
            "image_plane": True,
            "note": "no point cloud or DEM: results in image "
            "coordinates only, registration not run",
        }
    frames = load_frames(ctx)
    ref = reference_index(ctx, frames)
    image = read_image(frames.at[ref, "path"])
    h, w = image.shape[:2]
    if ctx.project.camera.file is not None:
        return _register_given(ctx, frames, ref, w, h)
    mask = image_mask(ctx, image)
    reg = ctx.project.registration
    options = reg.options(ctx.project.camera.distortion)
    approx = approximate_camera(ctx.project, w, h)
    # the reference frame's features (seconds for a learned matcher) while the cloud is read
    with in_background(image_features, image, options, mask=mask, name="features") as job:
        cloud = load_pointcloud(ctx)
        check_camera_in_cloud(approx, cloud, path=ctx.project.path)
        features = job.result()
    if reg.gcps is not None:
        approx = camera_from_gcps(
            reg.gcps, approx, crs=reg.gcps_crs, project_crs=ctx.project.project.crs
        )
    diag = ctx.out / "figures" / "registration"
    # the point cloud is older than the images: matches on moving ground would tilt the pose
    zones = load_zones(ctx)
    moving = (
        None
        if zones is None
        else list(zones.loc[zones["zone"].astype(str) != "stable", "geometry"]) or None
    )
    bar = ctx.progress(desc="register", total=None)

    def on_iteration(k, n, info):
        bar.total = n
        bar.update(1)
        text = f"iteration {k} of at most {n}: {info['matches']} matches, RMSE " + (
            f"{info['rmse_px']:.2f} px, held-out {info['heldout_median_px']:.2f} px"
            if "heldout_median_px" in info
            else f"{info['rmse_px']:.2f} px (coarse pose, {info['inliers']} inliers)"
        )
        if hasattr(bar, "set_postfix_str"):
            bar.set_postfix_str(text)
        log.info("register: %s", text)

    try:
        res = register_camera(
            image,
            cloud,
            approx,
            options,
            mask=mask,
            features=features,
            diag_dir=diag,
            exclude_polygons=moving,
            progress=on_iteration,
        )
    finally:
        bar.close()
    cam_path = ctx.path("camera.json")
    az, pitch, roll = approx.angles
    quality = res.quality()
    res.camera.save_json(
        cam_path,
        rmse_px=float(res.rmse_px),
        n_inliers=int(res.n_inliers),
        n_matches=int(res.n_matches),
        distortion_fitted=bool(res.distortion_fitted),
        matcher=reg.matcher,
        reference_frame=frames.at[ref, "stem"],
        reference_time=str(frames.at[ref, "time"]),
        crs=ctx.project.project.crs,
        approximate={
            "C": approx.C.tolist(),
            "azimuth_deg": az,
            "pitch_deg": pitch,
            "roll_deg": roll,
            "focal_px": approx.focal_px,
        },
        residual_figure="figures/registration/registration_residuals.png",
        **quality,
    )
    render_path = ctx.path("reference_render.npz")
    res.rendering.save_npz(render_path)
    summary = {
        "rmse_px": float(res.rmse_px),
        "n_inliers": int(res.n_inliers),
        "n_matches": int(res.n_matches),
        "matcher": reg.matcher,
        "focal_px": res.camera.focal_px,
        "centre": res.camera.C.tolist(),
        "angles_deg": list(res.camera.angles),
        "distortion_fitted": bool(res.distortion_fitted),
        "n_points_cloud": int(len(cloud.xyz)),
        "n_points_read": int(ctx.cache["pointcloud_counts"][1]),
        "camera_source": "registered",
        "heldout_px": quality["heldout_px"],
        "coverage": quality["coverage"],
        "iterations": len(res.iterations),
        "converged": bool(res.converged),
        "warnings": list(res.warnings),
    }
    return [cam_path, render_path], summary


def _register_given(ctx, frames, ref, w: int, h: int):
    """The register stage with a known camera (``[camera] file``): no matching; the cloud is
    rendered from the given camera and camera.json is the given camera, marked
    ``source: "given"``."""
    camera, given_meta = given_camera(ctx.project, w, h)
    cloud = load_pointcloud(ctx)
    check_camera_in_cloud(camera, cloud, path=ctx.project.camera.file)
    rendering = render(cloud, camera)
    if rendering.valid.sum() < 100:
        raise InputError(
            f"the point cloud is (almost) not visible from the given camera "
            f"({int(rendering.valid.sum())} rendered pixels); check the camera's "
            "pose and the point cloud's CRS",
            path=ctx.project.camera.file,
            key="camera.file",
        )
    keep = {
        k: given_meta[k] for k in ("rmse_px", "n_inliers", "distortion_fitted") if k in given_meta
    }
    cam_path = ctx.path("camera.json")
    camera.save_json(
        cam_path,
        **keep,
        source="given",
        camera_file=str(ctx.project.camera.file),
        converged=True,
        reference_frame=frames.at[ref, "stem"],
        reference_time=str(frames.at[ref, "time"]),
        crs=ctx.project.project.crs,
    )
    render_path = ctx.path("reference_render.npz")
    rendering.save_npz(render_path)
    log.info("register: the camera was given (%s), not registered", ctx.project.camera.file)
    summary = {
        "camera_source": "given",
        "camera_file": str(ctx.project.camera.file),
        "rmse_px": keep.get("rmse_px"),
        "focal_px": camera.focal_px,
        "centre": camera.C.tolist(),
        "angles_deg": list(camera.angles),
        "n_points_cloud": int(len(cloud)),
        "n_points_read": int(ctx.cache["pointcloud_counts"][1]),
        "n_rendered_pixels": int(rendering.valid.sum()),
    }
    return [cam_path, render_path], summary


def input_files(project) -> list:
    """The point cloud or DEM + orthophoto, GCPs, image mask, zones and known camera."""
    pc = project.pointcloud
    return [
        pc.path,
        pc.dem,
        pc.orthophoto,
        project.registration.gcps,
        project.images.mask,
        project.zones.path,
        project.camera.file,
    ]


def reference_inputs(ctx) -> dict:
    """Fingerprint entries beyond the files: the reference frame (its file signature from
    frames.parquet, None before frames; ``images.reference``, ``images.banner_rows``) and
    the known camera's content. Only the reference frame, so new images do not
    re-register the camera."""
    try:
        frames = load_frames(ctx)
        ref_sig = file_signature(Path(frames.at[reference_index(ctx, frames), "path"]))
    except (OSError, KeyError, ValueError, InputError, ImportError):
        ref_sig = None
    im = ctx.project.images
    return {
        "reference": [ref_sig, im.reference, im.banner_rows],
        "camera_file": content_hash(ctx.project.camera.file),
    }


STAGE = Stage(
    "register",
    run,
    sections=("camera", "pointcloud", "registration", "project", "zones"),
    upstream=(),
    inputs=input_files,
    extra=reference_inputs,
)
