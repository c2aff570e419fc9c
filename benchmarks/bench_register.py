"""Registration benchmark: wall seconds and accuracy of ``register_camera`` on frame 0 of
1024x768 scenes from ``sample.scene.make_scene`` (seeds the registration was not tuned on),
from the scene's project.toml approximate camera, per matcher.

    .venv/bin/python benchmarks/bench_register.py                       # seeds 11 23, all matchers
    .venv/bin/python benchmarks/bench_register.py --seeds 11 --matchers lightglue

Scenes (2 frames, no snow / fog / jitter) are generated once into ``--cache`` (default
``${TLV_BENCH_CACHE:-~/.cache/timelapse-velocity/bench}/register``). For each run: wall seconds,
iterations, per-iteration seconds, held-out error, warnings, and the truth check (the visible
cloud projected by the registered vs the true camera: median / p90 px; target <= 0.5 / 1.5).
Target (issue 16): LightGlue <= 60 s per 1024x768 frame on the 2-core machine. JSON lines on
stdout, the 1-min load average with each line (the machine may be shared).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def _scene(cache: Path, seed: int) -> Path:
    from timelapse_velocity.sample.scene import make_scene

    d = cache / f"scene_seed{seed}"
    if not (d / "truth" / "camera.json").is_file():
        make_scene(d, seed=seed, n_frames=2, jitter_frames=[], fog_frames=[], snow_frames=[])
    return d


def run_one(scene: Path, matcher: str) -> dict:
    from PIL import Image

    from timelapse_velocity.camera import Camera
    from timelapse_velocity.errors import RegistrationError
    from timelapse_velocity.pointcloud import read_pointcloud
    from timelapse_velocity.registration import register_camera
    from timelapse_velocity.registration_options import RegistrationOptions
    from timelapse_velocity.sample.metrics import approximate_camera

    truth = Camera.load_json(scene / "truth" / "camera.json")
    image = np.asarray(Image.open(sorted((scene / "images").glob("*.jpg"))[0]).convert("RGB"))
    approx = approximate_camera(scene)
    cloud = read_pointcloud(scene / "uav_2022.laz")
    mask = np.ones(image.shape[:2], bool)
    mask[:20] = False  # burnt-in banner
    out = {"scene": scene.name, "matcher": matcher, "load_1min": os.getloadavg()[0]}
    t0 = time.perf_counter()
    try:
        res = register_camera(image, cloud, approx, RegistrationOptions(matcher=matcher), mask=mask)
    except RegistrationError as exc:
        out.update(seconds=round(time.perf_counter() - t0, 1), error=str(exc)[:300])
        return out
    out["seconds"] = round(time.perf_counter() - t0, 1)
    valid = np.asarray(res.rendering.valid, bool)
    xyz = np.asarray(res.rendering.xyz)[valid].astype(float)
    pt, _ = truth.project(xyz)
    pr, _ = res.camera.project(xyz)
    e = np.linalg.norm(pt - pr, axis=1)[truth.in_image(pt)]
    out.update(
        iterations=len(res.iterations),
        iteration_seconds=[round(i["seconds"], 1) for i in res.iterations],
        truth_median_px=round(float(np.median(e)), 3),
        truth_p90_px=round(float(np.percentile(e, 90)), 3),
        heldout_px={k: round(v, 3) for k, v in res.heldout_px.items()},
        converged=res.converged,
        warnings=res.warnings,
    )
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[11, 23])
    ap.add_argument("--matchers", nargs="+", default=["lightglue", "sift", "xfeat"])
    ap.add_argument(
        "--cache",
        type=Path,
        default=Path(
            os.environ.get(
                "TLV_BENCH_CACHE", Path.home() / ".cache" / "timelapse-velocity" / "bench"
            )
        )
        / "register",
    )
    args = ap.parse_args(argv)
    args.cache.mkdir(parents=True, exist_ok=True)
    for seed in args.seeds:
        scene = _scene(args.cache, seed)
        for m in args.matchers:
            print(json.dumps(run_one(scene, m)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
