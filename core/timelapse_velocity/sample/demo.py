"""``timelapse-velocity demo``: run the sample scene and compare the results with its truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from ..camera import Camera, rotation_angle_deg
from ..config import load_project
from ..pipeline import NullProgress, run
from .scene import make_scene, true_velocity_at


def find_sample_dir() -> Path | None:
    """The bundled sample_data/ (current folder first, then the source checkout)."""
    here = Path(__file__).resolve()
    for cand in (Path.cwd() / "sample_data", here.parents[2] / "sample_data"):
        if (cand / "project.toml").is_file():
            return cand
    return None


def compare_with_truth(scene_dir: Path, output_dir: Path) -> dict:
    """Registration and velocity errors of a finished run of the sample scene."""
    truth_cam = Camera.load_json(scene_dir / "truth" / "camera.json")
    cam = Camera.load_json(output_dir / "camera.json")
    meta = json.loads((output_dir / "camera.json").read_text())
    vel = pd.read_parquet(output_dir / "work" / "velocities.parquet")
    lod = pd.read_parquet(output_dir / "work" / "lod.parquet")
    out = {
        "rmse_px": meta.get("rmse_px"),
        "rotation_error_deg": rotation_angle_deg(cam.R, truth_cam.R),
        "centre_error_m": float(np.linalg.norm(cam.C - truth_cam.C)),
        "focal_error_pct": 100.0 * (cam.focal_px / truth_cam.focal_px - 1.0),
    }
    g = vel[(vel["kind"] == "grid") & (vel["zone"] == "moving")]
    if "outlier" in g:
        g = g[~g["outlier"].astype(bool)]
    if len(g):
        # true velocity of the material point over the interval: average of the field at the
        # start and end positions (the field is steady)
        v0 = true_velocity_at(scene_dir, g["E"].to_numpy(), g["N"].to_numpy())
        v1 = true_velocity_at(
            scene_dir, (g["E"] + g["dx_m"]).to_numpy(), (g["N"] + g["dy_m"]).to_numpy()
        )
        vt = 0.5 * (np.linalg.norm(v0, axis=1) + np.linalg.norm(v1, axis=1))
        med_true = float(np.nanmedian(vt))
        med = float(g["v3d_m_per_day"].median())
        out.update(
            median_moving_m_per_day=med,
            true_median_moving_m_per_day=med_true,
            median_error_pct=100.0 * (med / med_true - 1.0),
            n_moving_velocities=int(len(g)),
            median_abs_error_m_per_day=float(np.nanmedian(np.abs(g["v3d_m_per_day"] - vt))),
        )
    la = lod[lod["interval"] == "all"]
    if len(la):
        out["lod_m_per_day"] = float(la["lod_m_per_day"].iloc[0])
    return out


def format_comparison(c: dict) -> str:
    lines = [
        "Sample scene vs truth:",
        f"  registration RMSE          {c['rmse_px']:.2f} px",
        f"  camera rotation error      {c['rotation_error_deg']:.3f} deg",
        f"  camera centre error        {c['centre_error_m']:.2f} m",
        f"  focal length error         {c['focal_error_pct']:+.2f} %",
    ]
    if "median_moving_m_per_day" in c:
        lines += [
            f"  moving zone median v3d     {c['median_moving_m_per_day']:.3f} m/day "
            f"(truth {c['true_median_moving_m_per_day']:.3f} m/day, "
            f"{c['median_error_pct']:+.1f} %)"
        ]
    if "lod_m_per_day" in c:
        lines.append(f"  stable zone LoD            {c['lod_m_per_day']:.4f} m/day")
    return "\n".join(lines)


def run_demo(scene_dir: Path | None = None, *, force: bool = False, progress=None) -> dict:
    """Generate (if needed) and run the sample scene; returns {'ok', 'text', 'comparison'}."""
    if scene_dir is None:
        scene_dir = find_sample_dir()
        if scene_dir is None:
            scene_dir = Path.cwd() / "sample_data"
    scene_dir = Path(scene_dir)
    if not (scene_dir / "project.toml").is_file():
        make_scene(scene_dir)
    project = load_project(scene_dir / "project.toml")
    run(project, force=force, progress=progress or NullProgress)
    c = compare_with_truth(scene_dir, project.output_dir)
    ok = abs(c.get("median_error_pct", 1e9)) <= 25.0
    outputs = sorted(
        str(p.relative_to(project.output_dir))
        for p in project.output_dir.glob("*")
        if p.name != "work"
    )
    text = format_comparison(c) + f"\n\nOutputs in {project.output_dir}: " + ", ".join(outputs)
    return {"ok": ok, "text": text, "comparison": c, "output_dir": project.output_dir}
