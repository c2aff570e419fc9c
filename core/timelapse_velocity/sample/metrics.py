"""Errors of a finished run on a synthetic scene against its truth (tests and benchmarks).

:func:`scene_truth_metrics` gathers: the registered reference camera against the true one
(rotation deg, centre m, focal length %, principal point px); truth ground points (the true
camera's ray hits on a pixel grid over the visible ground) reprojected by the registered
camera (median and p90 px); the moving-zone velocities per interval against the true field
(median abs error m/day, share within max(0.02 m/day, 20 %), direction error deg); the
stable zone's LoD and p95 speed (m/day); and the registration's own quality keys from
``camera.json`` where present (held-out reprojection, sigmas, coverage); and, under
``approx``, the errors of the project.toml's approximate camera (where registration starts).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from .. import camera_config
from ..camera import Camera, rotation_angle_deg
from ..config import load_project
from .scene import _tracer, _View, load_truth, true_velocity_at

#: a moving-zone velocity is "within" when its speed error is <= max(ABS, REL * true speed)
WITHIN_ABS_M_PER_DAY = 0.02
WITHIN_REL = 0.20
#: direction errors only where the true horizontal speed exceeds this (m/day)
MIN_DIRECTION_SPEED = 0.02
#: camera.json keys of the registration quality report copied when present
QUALITY_KEYS = (
    "heldout_px",
    "heldout_median_px",
    "heldout_p95_px",
    "coverage",
    "sigmas",
    "quality",
    "warnings",
    "converged",
    "rmse_px",
    "n_inliers",
)


def camera_errors(cam: Camera, truth: Camera) -> dict:
    """Registered vs true camera: rotation (deg), centre (m), focal (%), principal point (px)."""
    return {
        "rotation_error_deg": rotation_angle_deg(cam.R, truth.R),
        "centre_error_m": float(np.linalg.norm(cam.C - truth.C)),
        "focal_error_pct": 100.0 * (cam.focal_px / truth.focal_px - 1.0),
        "principal_point_error_px": float(np.linalg.norm(cam.K[:2, 2] - truth.K[:2, 2])),
    }


def truth_ground_points(scene_dir, step_px: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(pixels (N, 2), LV95 points (N, 3)) of the true reference camera's ray hits on a
    pixel grid (about 64 columns; ``step_px`` to choose) over the visible ground. Pixels
    the true lens model cannot image (corners beyond the fold of a strong barrel
    distortion, :meth:`Camera.fold_radius`: the true camera does not project the hit back
    onto the pixel) are left out."""
    truth = load_truth(scene_dir)
    cam, model = truth["camera"], truth["model"]
    step = step_px or max(4.0, cam.width / 64.0)
    ys, xs = np.mgrid[step / 2 : cam.height : step, step / 2 : cam.width : step]
    px = np.column_stack([xs.ravel(), ys.ravel()])
    v = _View(model, _tracer(truth), cam, px)
    h = v.hit
    xyz = np.column_stack([v.x[h] + model.E0, v.y[h] + model.N0, v.z[h]])
    back = cam.project(xyz)[0]
    with np.errstate(invalid="ignore"):
        imaged = np.linalg.norm(back - px[h], axis=1) < 0.01
    return px[h][imaged], xyz[imaged]


def ground_reprojection(scene_dir, cam: Camera) -> dict:
    """Truth ground points reprojected by ``cam``: distances (px) to where the true camera
    sees them: median, p90, max over the visible ground, and the point count."""
    px, xyz = truth_ground_points(scene_dir)
    uv, depth = cam.project(xyz)
    d = np.linalg.norm(uv - px, axis=1)
    d = np.where(depth > 0, d, np.inf)
    return {
        "ground_reproj_median_px": float(np.median(d)),
        "ground_reproj_p90_px": float(np.percentile(d, 90)),
        "ground_reproj_max_px": float(np.max(d)),
        "ground_points": int(len(d)),
    }


def velocity_errors(scene_dir, vel: pd.DataFrame) -> dict:
    """Moving-zone grid velocities against the true field (the mean of the field at the
    start and end positions; it is steady): per interval the median abs speed error and the
    median true speed; over all intervals the median of those, the share of velocities
    within max(0.02 m/day, 20 %), the share of intervals whose median speed is within that
    tolerance of the true median, the median direction error (deg) of the horizontal
    motion where the true speed exceeds 0.02 m/day."""
    g = vel[(vel["kind"] == "grid") & (vel["zone"] == "moving")]
    if "outlier" in g:
        g = g[~g["outlier"].astype(bool)]
    g = g[np.isfinite(g["v3d_m_per_day"].to_numpy(float))]
    if not len(g):
        return {"moving_velocities": 0}
    E, N = g["E"].to_numpy(float), g["N"].to_numpy(float)
    dx, dy, dz = (g[c].to_numpy(float) for c in ("dx_m", "dy_m", "dz_m"))
    dt = g["dt_days"].to_numpy(float)
    vt = 0.5 * (true_velocity_at(scene_dir, E, N) + true_velocity_at(scene_dir, E + dx, N + dy))
    vm = np.column_stack([dx, dy, dz]) / dt[:, None]
    st, sm = np.linalg.norm(vt, axis=1), np.linalg.norm(vm, axis=1)
    err = np.abs(sm - st)
    within = err <= np.maximum(WITHIN_ABS_M_PER_DAY, WITHIN_REL * st)
    th = np.hypot(vt[:, 0], vt[:, 1])
    ok = th > MIN_DIRECTION_SPEED
    cosang = (vt[ok, 0] * vm[ok, 0] + vt[ok, 1] * vm[ok, 1]) / np.maximum(
        th[ok] * np.hypot(vm[ok, 0], vm[ok, 1]), 1e-12
    )
    ang = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    per = []
    key = pd.MultiIndex.from_frame(g[["t_start", "t_end"]]).codes
    code = key[0] * (key[1].max() + 1) + key[1]
    for c in np.unique(code):
        m = code == c
        mt, mm = float(np.median(st[m])), float(np.median(sm[m]))
        per.append(
            {
                "median_abs_error": float(np.median(err[m])),
                "median_true": mt,
                "ok": abs(mm - mt) <= max(WITHIN_ABS_M_PER_DAY, WITHIN_REL * mt),
            }
        )
    mae = float(np.median([p["median_abs_error"] for p in per]))
    mtrue = float(np.median([p["median_true"] for p in per]))
    return {
        "moving_velocities": int(len(g)),
        "intervals": len(per),
        "moving_median_abs_error_m_per_day": mae,
        "moving_true_median_m_per_day": mtrue,
        "moving_median_abs_error_pct": 100.0 * mae / mtrue if mtrue > 0 else math.nan,
        "moving_within_share": float(within.mean()),
        "intervals_within_share": float(np.mean([p["ok"] for p in per])),
        "direction_error_median_deg": float(np.median(ang)) if ang.size else math.nan,
    }


def stable_stats(vel: pd.DataFrame, lod: pd.DataFrame | None) -> dict:
    """Stable-zone LoD ("all" row of lod.parquet) and p95 of the stable grid speeds (m/day);
    the true speed there is 0. With the velocities' theoretical sigma (``sigma_v_m_per_day``):
    its median, the ratio p95 / that median, and the p95 of each speed over its own sigma
    (``stable_p95_of_v_over_sigma_v``: intervals of different lengths and frames of
    different quality each held to their own sigma; acceptance: <= 2)."""
    out: dict = {}
    if lod is not None and len(lod):
        la = lod[lod["interval"] == "all"]
        if len(la):
            out["lod_m_per_day"] = float(la["lod_m_per_day"].iloc[0])
    s = vel[(vel["kind"] == "grid") & (vel["zone"] == "stable")]
    if "outlier" in s:
        s = s[~s["outlier"].astype(bool)]
    v = s["v3d_m_per_day"].to_numpy(float)
    v = v[np.isfinite(v)]
    out["stable_velocities"] = int(v.size)
    if v.size:
        out["stable_p95_m_per_day"] = float(np.percentile(v, 95))
        out["stable_median_m_per_day"] = float(np.median(v))
    if "sigma_v_m_per_day" in s:
        sig = s["sigma_v_m_per_day"].to_numpy(float)
        speed = s["v3d_m_per_day"].to_numpy(float)
        both = np.isfinite(sig) & np.isfinite(speed) & (sig > 0)
        if both.any():
            out["stable_p95_of_v_over_sigma_v"] = float(np.percentile(speed[both] / sig[both], 95))
        sig = sig[np.isfinite(sig)]
        if sig.size and v.size:
            # the theoretical speed sigma (registration RMSE and range) the p95 is held to
            out["stable_sigma_v_median_m_per_day"] = float(np.median(sig))
            out["stable_p95_over_sigma_v"] = float(np.percentile(v, 95) / np.median(sig))
    return out


def approximate_camera(scene_dir) -> Camera:
    """The project.toml's approximate camera as a run starts from it (the pipeline's reader
    of ``[camera]``), for the size of the scene's true camera."""
    d = Path(scene_dir)
    truth = Camera.load_json(d / "truth" / "camera.json")
    project = load_project(d / "project.toml", check_files=False)
    return camera_config.approximate_camera(project, truth.width, truth.height)


def scene_truth_metrics(scene_dir, output_dir=None) -> dict:
    """All truth metrics of a run (``output_dir``: default ``scene_dir/out``); the parts
    whose outputs are missing (e.g. a run that stopped after ``register``) are left out."""
    scene_dir = Path(scene_dir)
    out_dir = Path(output_dir) if output_dir is not None else scene_dir / "out"
    truth_cam = Camera.load_json(scene_dir / "truth" / "camera.json")
    approx = approximate_camera(scene_dir)  # where registration started from
    a_err = camera_errors(approx, truth_cam)
    a_rep = ground_reprojection(scene_dir, approx)
    res: dict = {
        "approx": {
            "rotation_error_deg": a_err["rotation_error_deg"],
            "centre_error_m": a_err["centre_error_m"],
            "focal_error_pct": a_err["focal_error_pct"],
            "ground_reproj_median_px": a_rep["ground_reproj_median_px"],
        }
    }
    cam_json = out_dir / "camera.json"
    if not cam_json.is_file():  # a run that stopped after register: the work copy
        cam_json = out_dir / "work" / "camera.json"
    if cam_json.is_file():
        cam = Camera.load_json(cam_json)
        res.update(camera_errors(cam, truth_cam))
        res.update(ground_reprojection(scene_dir, cam))
        meta = json.loads(cam_json.read_text())
        res["quality"] = {k: meta[k] for k in QUALITY_KEYS if k in meta}
        for k, v in meta.items():  # any other held-out / sigma keys of the quality report
            if ("heldout" in k or "sigma" in k) and k not in res["quality"]:
                res["quality"][k] = v
    vel_p = out_dir / "work" / "velocities.parquet"
    if vel_p.is_file():
        vel = pd.read_parquet(vel_p)
        lod_p = out_dir / "work" / "lod.parquet"
        lod = pd.read_parquet(lod_p) if lod_p.is_file() else None
        res.update(velocity_errors(scene_dir, vel))
        res.update(stable_stats(vel, lod))
    return res
