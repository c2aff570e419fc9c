"""Sample-scene generator with ground truth (a synthetic Grabengufer-like webcam).

``make_scene(out_dir)`` writes a complete project (images, UAV point cloud, zones, survey,
project.toml) plus ``truth/`` (true camera, per-frame effects, velocity and DEM rasters,
survey truth, scene.json). The world is procedural (:mod:`terrain`) and the images
are ray cast (:mod:`render`), so everything is deterministic in ``seed``.

Truth helpers for tests: :func:`true_pixel_tracks`, :func:`true_velocity_at`,
:func:`load_truth`. Run ``python -m timelapse_velocity.sample.scene OUT_DIR``.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
from datetime import datetime, timedelta
from pathlib import Path
from zoneinfo import ZoneInfo

import cv2
import numpy as np
import pandas as pd

from ..camera import Camera
from ..errors import InputError, MissingFileError
from ..io_utils import atomic_write_text
from . import outputs as so
from .render import (
    TerrainTracer,
    burn_banner,
    cloud_shadow,
    shade,
    sky_colour,
    snow_cover,
    sun_position,
    sun_vector,
    sun_visibility,
    to_uint8,
    vignette,
)
from .terrain import SceneModel, default_params

TZ = "Europe/Zurich"
CAMERA_H = 2800.0
FOCAL_PX_1024 = 800.0
PIXEL_UM_1024 = 5.6
UAV_DAYS_BEFORE = 21.0


# ---- scene set-up -------------------------------------------------------------------------
def true_reference_camera(params: dict, width: int, height: int) -> Camera:
    """True reference camera (world coordinates EPSG:2056) of the scene (a scene-family
    variant's own camera when ``params`` holds one, see :func:`make_scene`)."""
    if "variant_camera" in params:
        c = params["variant_camera"]
        return Camera.from_pose(
            width,
            height,
            c["position"],
            c["azimuth_deg"],
            c["pitch_deg"],
            c["roll_deg"],
            focal_px=c["focal_px"],
            cx=c["principal_point"][0],
            cy=c["principal_point"][1],
            dist=c["dist"],
        )
    sc = width / 1024.0
    f = FOCAL_PX_1024 * sc
    cam = params["camera"]
    return Camera.from_pose(
        width,
        height,
        (params["origin_EN"][0], params["origin_EN"][1], CAMERA_H),
        cam["azimuth_deg"],
        cam["pitch_deg"],
        cam["roll_deg"],
        focal_length_mm=f * PIXEL_UM_1024 / sc / 1000.0,
        pixel_size_um=PIXEL_UM_1024 / sc,
        cx=(width - 1) / 2 + 7.3 * sc,
        cy=(height - 1) / 2 - 5.1 * sc,
        dist=[-0.05, 0.01, 0.0, 0.0, 0.0],
    )


def _rotation_small(rvec) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))
    return R


def frame_camera(ref: Camera, jitter_rvec) -> Camera:
    """Camera of one frame: the reference rotated by the small jitter rotation (camera frame)."""
    cam = ref.copy()
    if np.any(jitter_rvec):
        cam.R = _rotation_small(jitter_rvec) @ ref.R
    return cam


def _effect_frames(n: int, fracs) -> list[int]:
    return sorted({int(round(f * (n - 1))) for f in fracs if 0 < round(f * (n - 1)) < n})


def _frame_schedule(seed: int, n_frames: int, start: str, jitter_frames, fog_frames, snow_frames):
    """Per frame: local time, jitter rotation vector (rad), fog, snow kind."""
    rng = np.random.default_rng(seed + 1000)
    tz = ZoneInfo(TZ)
    y, m, d = (int(v) for v in start.split("-"))
    if jitter_frames is None:
        jitter_frames = _effect_frames(n_frames, (0.25, 0.6, 0.85))
    if fog_frames is None:
        fog_frames = {i: f for i, f in zip(_effect_frames(n_frames, (0.45, 0.72)), (0.80, 0.965))}
    elif not isinstance(fog_frames, dict):
        fog_frames = {i: f for i, f in zip(fog_frames, (0.80, 0.965, 0.9, 0.9))}
    if snow_frames is None:
        snow_frames = {0: "remaining"}
        if n_frames > 4:
            snow_frames[1] = "remaining_less"
        if n_frames > 2:
            snow_frames[n_frames - 1] = "dusting"
    elif not isinstance(snow_frames, dict):
        snow_frames = {i: "dusting" for i in snow_frames}
    frames = []
    for k in range(n_frames):
        t = datetime(y, m, d, 12, 0, 0, tzinfo=tz) + timedelta(days=7 * k)
        t = t + timedelta(
            seconds=float(rng.integers(0, 3600)), milliseconds=float(rng.integers(0, 1000))
        )
        rv = np.zeros(3)
        ang = 0.0
        if k in jitter_frames and k != 0:
            ang = float(rng.uniform(0.05, 0.3))
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            rv = axis * math.radians(ang)
        frames.append(
            {
                "index": k,
                "time": t,
                "jitter_rvec": rv,
                "jitter_deg": ang,
                "fog": float(fog_frames.get(k, 0.0)),
                "snow": snow_frames.get(k, ""),
            }
        )
    return frames


def _variant_schedule(rows: list[dict]) -> list[dict]:
    """A scene-family variant's frames (see :func:`make_scene`) in the schedule's form."""
    frames = []
    for k, r in enumerate(rows):
        rv = np.asarray(r.get("jitter_rvec", (0.0, 0.0, 0.0)), float)
        t = datetime.fromisoformat(r["time"]).astimezone(ZoneInfo(TZ))
        frames.append(
            {
                "index": k,
                "time": t,
                "jitter_rvec": rv,
                "jitter_deg": math.degrees(float(np.linalg.norm(rv))),
                "fog": float(r.get("fog", 0.0)),
                "snow": r.get("snow", ""),
                "gain": float(r.get("gain", 1.0)),
                "cloud": float(r.get("cloud", 0.0)),
                "cloud_shift": list(r.get("cloud_shift", (0.0, 0.0))),
                "off_schedule": bool(r.get("off_schedule", False)),
            }
        )
    return frames


def frame_file_name(t: datetime) -> str:
    """``mYYMMDDhhmmssmmm.jpg`` in local time."""
    return t.strftime("m%y%m%d%H%M%S") + f"{t.microsecond // 1000:03d}.jpg"


# ---- geometry cache for one camera -----------------------------------------------------------
class _View:
    """Per-pixel ray-cast geometry of one camera (local coordinates)."""

    def __init__(
        self, model: SceneModel, tracer: TerrainTracer, cam: Camera, px=None, pad: int = 0
    ):
        C = cam.C - np.array([model.E0, model.N0, 0.0])
        self.pad = pad
        self.shape = (cam.height + 2 * pad, cam.width + 2 * pad)
        if px is None:
            yy, xx = np.mgrid[-pad : cam.height + pad, -pad : cam.width + pad]
            px = np.column_stack([xx.ravel(), yy.ravel()]).astype(float)
        self.px = px
        self.inner = (
            (px[:, 0] >= 0)
            & (px[:, 0] <= cam.width - 1)
            & (px[:, 1] >= 0)
            & (px[:, 1] <= cam.height - 1)
        )
        self.dirs = cam.rays(px)
        self.t = tracer.trace(C, self.dirs)
        self.hit = np.isfinite(self.t)
        p = C + np.where(self.hit, self.t, 0.0)[:, None] * self.dirs
        self.x, self.y, self.z = p[:, 0], p[:, 1], p[:, 2]
        self.normals = np.zeros_like(self.dirs)
        self.normals[:, 2] = 1.0
        self.fp = np.ones(len(px))
        self.moving = np.zeros(len(px), bool)
        h = self.hit
        if h.any():
            n = model.normals(self.x[h], self.y[h], self.z[h])
            self.normals[h] = n
            cos_i = np.clip(-(n * self.dirs[h]).sum(1), 0.15, 1.0)
            self.fp[h] = self.t[h] / cam.focal_px / np.sqrt(cos_i)
            self.moving[h] = model.moving_mask(self.x[h], self.y[h])


def _sunlit(model, tracer, view: _View, sun, fr, shadows: bool, sub: int = 4) -> np.ndarray:
    """(hits,) direct-sun factor of the view's ground pixels: cast shadows (traced on every
    ``sub``-th pixel, interpolated) times partial-cloud shadows (frames with ``cloud`` > 0)."""
    from scipy.ndimage import map_coordinates

    h = view.hit
    lit = np.ones(int(h.sum()))
    if shadows:
        H2, W2 = view.shape
        rows, cols = np.mgrid[0 : H2 + sub : sub, 0 : W2 + sub : sub]
        rows, cols = np.minimum(rows, H2 - 1), np.minimum(cols, W2 - 1)
        k = (rows * W2 + cols).ravel()
        vis = np.ones(k.size)
        kh = k[h[k]]
        vis[h[k]] = sun_visibility(tracer, view.x[kh], view.y[kh], view.z[kh], sun)
        yy, xx = np.divmod(np.nonzero(h)[0], W2)
        lit = map_coordinates(
            vis.reshape(rows.shape), [yy / sub, xx / sub], order=1, mode="nearest"
        )
    if fr.get("cloud", 0.0) > 0:
        lit = lit * cloud_shadow(model, view.x[h], view.y[h], fr["cloud"], fr["cloud_shift"])
    return lit


def _radiance(model, view: _View, albedo, sun, fr, sunlit=None) -> np.ndarray:
    """Linear radiance (H+2p, W+2p, 3) of the view (terrain shading, snow, haze, fog, sky);
    ``sunlit`` (hits,): optional direct-sun factor (shadows)."""
    lin = np.empty((len(view.px), 3))
    h = view.hit
    alb = albedo
    if fr["snow"]:
        cov = snow_cover(model, view.x[h], view.y[h], view.z[h], fr["snow"])
        alb = alb * (1 - cov[:, None]) + np.array([0.86, 0.88, 0.92]) * cov[:, None]
    lin[h] = shade(alb, view.normals[h], sun, sunlit=sunlit)
    lin[~h] = sky_colour(view.dirs[~h])
    t = np.where(h, view.t, 5000.0)
    a = (1 - np.exp(-t / 3500.0))[:, None] * 0.6
    lin = lin * (1 - a) + np.array([0.95, 0.97, 1.0]) * a
    if fr["fog"] > 0:
        ff = (fr["fog"] * (0.55 + 0.45 * (1 - np.exp(-t / 120.0))))[:, None]
        lin = lin * (1 - ff) + np.array([0.82, 0.84, 0.86]) * ff
    return lin.reshape(*view.shape, 3)


def _jitter_warp(ref: Camera, cam: Camera, pad: int) -> np.ndarray:
    """Sampling positions (2, H, W) (row, col in the padded reference image) of each pixel of
    the rotated camera ``cam``: same centre, so the warp is exact (no parallax)."""
    yy, xx = np.mgrid[0 : cam.height, 0 : cam.width]
    px = np.column_stack([xx.ravel(), yy.ravel()]).astype(float)
    q, _ = ref.project(ref.C + cam.rays(px))
    return np.stack(
        [q[:, 1].reshape(cam.height, cam.width) + pad, q[:, 0].reshape(cam.height, cam.width) + pad]
    )


def _finish(lin, fr, rng, vig) -> np.ndarray:
    """Vignetting, exposure, sensor noise, gamma, banner -> (H, W, 3) uint8 BGR."""
    gain = 1.0 + 0.05 * rng.standard_normal()
    if "gain" in fr:  # a scene-family frame's exposure
        gain *= fr["gain"]
    rgb = to_uint8(lin * vig[..., None], rng, gain=gain)
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    burn_banner(bgr, fr["time"].strftime("%d.%m.%Y %H:%M:%S") + "  sample-grabengufer  TLV")
    return bgr


# ---- main entry -----------------------------------------------------------------------------
def scene_params(
    seed: int = 0,
    width: int = 1024,
    height: int = 768,
    n_frames: int = 21,
    start: str = "2022-06-06",
) -> dict:
    """All parameters of a scene (world + camera + sequence), JSON-serialisable."""
    p = default_params(seed)
    rng = np.random.default_rng(seed + 3)
    p["camera"] = {
        "azimuth_deg": p["azimuth_deg"] + 3.0 + float(rng.uniform(-0.5, 0.5)),
        "pitch_deg": 9.0 + float(rng.uniform(-0.3, 0.3)),
        "roll_deg": 0.4 + float(rng.uniform(-0.2, 0.2)),
    }
    p.update(
        {
            "width": int(width),
            "height": int(height),
            "n_frames": int(n_frames),
            "start": start,
            "uav_days_before": UAV_DAYS_BEFORE,
            "tracer_step_m": 1.0 if width >= 512 else 2.0,
        }
    )
    return p


def make_scene(
    out_dir,
    *,
    seed: int = 0,
    n_frames: int = 21,
    width: int = 1024,
    height: int = 768,
    start: str = "2022-06-06",
    uav_spacing_m: float = 0.33,
    jitter_frames=None,
    fog_frames=None,
    snow_frames=None,
    write_pointcloud=True,
    uav_points: int | None = None,
    grid_points: int = 2000,
    batch_frames: int = 11,
    progress=None,
    variant: dict | None = None,
) -> dict:
    """Write the sample scene into ``out_dir``; return a summary dict (also truth/scene.json).

    Deterministic in ``seed``. ``jitter_frames``/``fog_frames``/``snow_frames``: None picks
    the defaults (a few jittered frames, two fog frames, snow on the first two and last
    frame); a list (or dict frame -> fog density / snow kind) overrides. ``uav_points``: a
    target size of the UAV cloud; when given, it sets the grid spacing (instead of
    ``uav_spacing_m``) to the one that comes closest to it (see
    :func:`outputs.spacing_for_points`). ``grid_points``/``batch_frames`` go into
    the project.toml's ``[tracking]``. ``progress``: optional callable
    ``progress(step: str, fraction: float)``. Prints nothing.

    ``variant``: a scene of the test family (built by :mod:`family`, which documents
    it) instead of the sample; a JSON-serialisable dict with ``world`` (parameters merged into
    the world's: ``ridge``, ``wall``, ``stone_scale``, ``tracer`` extents), ``camera`` (the true
    camera: position, angles, ``focal_px``, ``principal_point``, ``dist``, ``pixel_size_um``),
    ``frames`` (one dict per image: ISO ``time``, ``jitter_rvec`` rad, ``fog``, ``snow`` kind,
    ``gain``, ``cloud`` cover and ``cloud_shift`` m, ``off_schedule``), ``shadows`` (bool: cast
    shadows), ``uav_days_before`` and ``approx`` (the project.toml camera's offsets:
    ``offset_m`` (3,), ``angles_deg`` (3,), ``focal_scale``). ``n_frames``, ``start``,
    ``jitter_frames``, ``fog_frames``, ``snow_frames``, ``grid_points`` and ``batch_frames``
    are then ignored (the project.toml keeps the default settings). None: the sample scene,
    byte-identical to earlier versions.
    """
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "truth").mkdir(parents=True, exist_ok=True)
    for old in (out / "images").glob("m*.jpg"):
        old.unlink()

    def report(step, frac):
        if progress is not None:
            progress(step, float(frac))

    report("world", 0.0)
    if variant is not None:
        n_frames = len(variant["frames"])
        start = variant["frames"][0]["time"][:10]
    params = scene_params(seed, width, height, n_frames, start)
    if variant is not None:
        params.update(variant.get("world", {}))
        params["uav_days_before"] = float(variant.get("uav_days_before", UAV_DAYS_BEFORE))
        params["variant_camera"] = variant["camera"]
        params["variant_name"] = variant.get("name", "")
    model = SceneModel(params)
    tracer = TerrainTracer(model, step=params["tracer_step_m"], **params.get("tracer", {}))
    ref = true_reference_camera(params, width, height)
    if variant is not None:
        frames = _variant_schedule(variant["frames"])
    else:
        frames = _frame_schedule(seed, n_frames, start, jitter_frames, fog_frames, snow_frames)
    shadows = bool(variant and variant.get("shadows"))
    t_ref = frames[0]["time"]
    vig = vignette(width, height)
    report("ray casting", 0.05)
    pad = int(math.ceil(ref.focal_px * math.tan(math.radians(0.35)))) + 3
    view0 = _View(model, tracer, ref, pad=pad)
    # stable albedo is computed once; moving pixels carry their back-advected positions
    h0 = view0.hit
    alb0 = model.albedo(view0.x[h0], view0.y[h0], view0.fp[h0])
    mov0 = view0.moving[h0]
    bx, by = view0.x[h0][mov0], view0.y[h0][mov0]
    fp_mov = view0.fp[h0][mov0]
    t_prev = 0.0
    rows = []
    for k, fr in enumerate(frames):
        report("frames", 0.1 + 0.6 * k / n_frames)
        days = (fr["time"] - t_ref).total_seconds() / 86400.0
        rng = np.random.default_rng([seed, 17, k])
        bx, by = model.flow(bx, by, -(days - t_prev))  # incremental: flows commute
        t_prev = days
        alb = alb0.copy()
        if bx.size:
            alb[mov0] = model.albedo(bx, by, fp_mov)
        s_az, s_el = sun_position(fr["time"])
        sun = sun_vector(s_az, s_el)
        sunlit = None
        if variant is not None:
            sunlit = _sunlit(model, tracer, view0, sun, fr, shadows)
        lin = _radiance(model, view0, alb, sun, fr, sunlit)
        if np.any(fr["jitter_rvec"]):
            from scipy.ndimage import map_coordinates

            coords = _jitter_warp(ref, frame_camera(ref, fr["jitter_rvec"]), pad)
            # corners of a wide, strongly distorted lens may have no inverse (NaN or ~1e24):
            # edge values there (such coordinates crash map_coordinates); a no-op elsewhere
            coords = np.nan_to_num(coords, nan=-1.0, posinf=-1.0, neginf=-1.0)
            coords[0] = np.clip(coords[0], -1.0, lin.shape[0])
            coords[1] = np.clip(coords[1], -1.0, lin.shape[1])
            lin = np.stack(
                [map_coordinates(lin[..., c], coords, order=3, mode="nearest") for c in range(3)],
                axis=-1,
            )
        else:
            lin = lin[pad : pad + height, pad : pad + width]
        img = _finish(np.clip(lin, 0.0, None), fr, rng, vig)
        name = frame_file_name(fr["time"])
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
        (out / "images" / name).write_bytes(buf.tobytes())
        rv = fr["jitter_rvec"]
        rows.append(
            {
                "file": name,
                "time": fr["time"].isoformat(timespec="milliseconds"),
                "days": days,
                "jitter_deg": round(fr["jitter_deg"], 6),
                "jitter_rx": rv[0],
                "jitter_ry": rv[1],
                "jitter_rz": rv[2],
                "fog": fr["fog"],
                "snow": bool(fr["snow"]),
                "snow_kind": fr["snow"],
                "sun_azimuth_deg": round(s_az, 4),
                "sun_elevation_deg": round(s_el, 4),
            }
        )
        if variant is not None:
            rows[-1].update(gain=fr["gain"], cloud=fr["cloud"], off_schedule=fr["off_schedule"])
    _write_csv(out / "truth" / "frames.csv", rows)
    ref.save_json(out / "truth" / "camera.json", note="true reference camera (frame 0)")

    report("truth", 0.72)

    uav_time = t_ref - timedelta(days=params["uav_days_before"])
    vis = so.visibility_cells(model, view0)
    pixel_um = PIXEL_UM_1024 * 1024.0 / width
    f_mm = FOCAL_PX_1024 * PIXEL_UM_1024 / 1000.0
    if variant is not None:
        pixel_um = float(variant["camera"]["pixel_size_um"])
        f_mm = ref.focal_px * pixel_um / 1000.0
    summary = {
        "seed": seed,
        "t_ref": t_ref.isoformat(timespec="milliseconds"),
        "uav_time": uav_time.isoformat(),
        "n_frames": n_frames,
        "width": width,
        "height": height,
        "params": params,
        "camera_true": {
            "position": ref.C.tolist(),
            "azimuth_deg": ref.angles[0],
            "pitch_deg": ref.angles[1],
            "roll_deg": ref.angles[2],
            "focal_px": ref.focal_px,
            "focal_length_mm": f_mm,
            "pixel_size_um": pixel_um,
            "principal_point": ref.K[:2, 2].tolist(),
            "dist": ref.dist.tolist(),
        },
    }
    summary.update(so.velocity_summary(model, view0))
    so.write_truth_rasters(model, out / "truth", vis)
    so.write_zones(model, out / "zones.gpkg", vis)
    survey = so.write_survey(model, view0, ref, out, t_ref, frames, seed)
    summary["survey_points"] = survey
    if write_pointcloud:
        report("point cloud", 0.8)
        if uav_points is not None:
            uav_spacing_m = so.spacing_for_points(vis, int(uav_points))
        summary["uav"] = so.write_uav_laz(
            model, out / "uav_2022.laz", vis, uav_time, t_ref, seed, uav_spacing_m
        )
    if variant is None:
        so.write_project_toml(
            out / "project.toml", ref, seed, grid_points=grid_points, batch_frames=batch_frames
        )
        so.write_readme(out / "README.md", summary)
    else:
        so.write_variant_project_toml(
            out / "project.toml",
            ref,
            pixel_um,
            variant["approx"],
            variant.get("name", f"scene-{seed}"),
        )
    atomic_write_text(out / "truth" / "scene.json", json.dumps(summary, indent=2, default=_jd))
    report("done", 1.0)
    return summary


#: the paper-sized scene of the end-to-end benchmark (Hendrickx et al.: 2048x1536 webcam
#: frames, batches of S = 19 frames, a 45 x 45 grid, a UAV cloud of about 10 million points)
PAPER_SCENE = {
    "n_frames": 20,
    "width": 2048,
    "height": 1536,
    "uav_points": 10_000_000,
    "grid_points": 2025,
    "batch_frames": 19,
}


def paper_scene_kwargs(scale: float = 1.0, n_frames: int | None = None) -> dict:
    """:func:`make_scene` arguments of the paper-sized scene, optionally reduced: image sides
    times ``scale``, cloud target times ``scale**2`` (the same point density per pixel)."""
    kw = dict(PAPER_SCENE)
    if scale != 1.0:
        kw["width"] = int(round(kw["width"] * scale))
        kw["height"] = int(round(kw["height"] * scale))
        kw["uav_points"] = int(round(kw["uav_points"] * scale * scale))
    if n_frames is not None:
        kw["n_frames"] = int(n_frames)
    return kw


def make_paper_scene(
    out_dir, *, seed: int = 0, scale: float = 1.0, n_frames: int | None = None, progress=None
) -> dict:
    """The paper-sized scene (:data:`PAPER_SCENE`) in ``out_dir``: 20 weekly 2048x1536
    frames, a UAV cloud of about 10 M points, ``grid_points = 2025``, ``batch_frames = 19``;
    the sample's other settings (SIFT registration, 3 iterations). Deterministic in ``seed``.
    ``scale``/``n_frames`` make a reduced version (tests)."""
    return make_scene(out_dir, seed=seed, progress=progress, **paper_scene_kwargs(scale, n_frames))


def _jd(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, datetime):
        return o.isoformat()
    raise TypeError(type(o))


def _write_csv(path: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0].keys()), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.12g}" if isinstance(v, float) else v) for k, v in r.items()})
    atomic_write_text(path, buf.getvalue())


# ---- truth helpers ---------------------------------------------------------------------------
_CACHE: dict = {}


def load_truth(scene_dir) -> dict:
    """Truth of a scene folder: ``{"scene": scene.json dict, "camera": Camera (reference),
    "frames": DataFrame (truth/frames.csv, ``time`` tz-aware), "model": SceneModel,
    "cameras": [Camera per frame incl. jitter], "days": (S,) days since t_ref}``."""
    d = Path(scene_dir)
    sj = d / "truth" / "scene.json"
    if not sj.exists():
        raise MissingFileError("scene truth not found (expected truth/scene.json)", path=sj)
    key = (str(d.resolve()), sj.stat().st_mtime_ns)
    if key in _CACHE:
        return _CACHE[key]
    scene = json.loads(sj.read_text())
    cam = Camera.load_json(d / "truth" / "camera.json")
    frames = pd.read_csv(d / "truth" / "frames.csv")
    frames["time"] = pd.to_datetime(frames["time"].map(datetime.fromisoformat), utc=True)
    model = SceneModel(scene["params"])
    cams = [
        frame_camera(cam, r[["jitter_rx", "jitter_ry", "jitter_rz"]].to_numpy(float))
        for _, r in frames.iterrows()
    ]
    truth = {
        "scene": scene,
        "camera": cam,
        "frames": frames,
        "model": model,
        "cameras": cams,
        "days": frames["days"].to_numpy(float),
    }
    _CACHE[key] = truth
    return truth


def _tracer(truth) -> TerrainTracer:
    if "tracer" not in truth:
        params = truth["scene"]["params"]
        truth["tracer"] = TerrainTracer(
            truth["model"], step=params.get("tracer_step_m", 1.0), **params.get("tracer", {})
        )
    return truth["tracer"]


def true_velocity_at(scene_dir, E, N) -> np.ndarray:
    """True velocity (N, 3) (vE, vN, vH) in m/day at LV95 positions E (N,), N (N,) (the
    material velocity at that place, steady in time; 0 on stable ground)."""
    m = load_truth(scene_dir)["model"]
    return m.velocity3d(np.asarray(E, float) - m.E0, np.asarray(N, float) - m.N0)


def true_pixel_tracks(scene_dir, px, i0: int, frames) -> np.ndarray:
    """True image positions (len(frames), N, 2) of the material seen at pixels ``px`` (N, 2)
    of frame ``i0``: ray cast with frame i0's true camera (jitter included), advect the
    surface point over the elapsed time, project with each target frame's true camera.
    NaN where the pixel sees sky, or the moved point is outside the image or occluded."""
    truth = load_truth(scene_dir)
    model, cams, days = truth["model"], truth["cameras"], truth["days"]
    tracer = _tracer(truth)
    px = np.asarray(px, float).reshape(-1, 2)
    off = np.array([model.E0, model.N0, 0.0])
    cam0 = cams[i0]
    v0 = _View(model, tracer, cam0, px)
    out = np.full((len(frames), len(px), 2), np.nan)
    h = v0.hit
    for j, fi in enumerate(frames):
        if not h.any():
            break
        x, y = model.flow(v0.x[h], v0.y[h], days[fi] - days[i0])
        xyz = np.column_stack([x, y, model.z(x, y)]) + off
        cam = cams[fi]
        uv, depth = cam.project(xyz)
        ok = (depth > 0) & cam.in_image(uv)
        # occlusion: the target pixel's own ray must hit (about) this point
        if ok.any():
            vt = _View(model, tracer, cam, uv[ok])
            rng_pt = np.linalg.norm(xyz[ok] - cam.C, axis=1)
            vis = vt.hit & (np.abs(np.where(vt.hit, vt.t, 0) - rng_pt) < 0.02 + 0.002 * rng_pt)
            okk = np.nonzero(ok)[0]
            ok[okk[~vis]] = False
        uv[~ok] = np.nan
        out[j, h] = uv
    return out


def scene_parser(module: str, description: str) -> argparse.ArgumentParser:
    """The command line of ``python -m <module>``, which writes a scene into ``out_dir``."""
    ap = argparse.ArgumentParser(prog=f"python -m {module}", description=description)
    ap.add_argument("out_dir")
    return ap


def main(argv=None) -> int:
    ap = scene_parser(
        "timelapse_velocity.sample.scene", "Write the synthetic sample scene with truth."
    )
    for name, default in (("--seed", 0), ("--frames", 21), ("--width", 1024), ("--height", 768)):
        ap.add_argument(name, type=int, default=default)
    a = ap.parse_args(argv)
    if a.frames < 2 or a.width < 64 or a.height < 48:
        raise InputError("expected at least 2 frames and an image of at least 64x48 px")
    make_scene(a.out_dir, seed=a.seed, n_frames=a.frames, width=a.width, height=a.height)
    return 0


if __name__ == "__main__":
    sys.exit(main())
