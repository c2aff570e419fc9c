"""Benchmark: rendering N-million-point clouds to 2048x1536 and back-projecting pixels.

Synthetic textured terrain (LV95-sized coordinates, ~0.15-0.3 m spacing filling a webcam
view at 200-800 m). Prints one JSON object to stdout: per case the median / min / max wall
time of ``repeats`` runs, the process CPU time of the median run, and os.getloadavg() before
and after (the machine may be shared: compare CPU and wall time).

    python benchmarks/bench_render.py [--points 1 10 30] [--repeats 3] [--bp-points 2]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np


def make_cloud(n: int, seed: int = 0):
    """n points on a rough slope in front of the camera of :func:`make_camera`."""
    from timelapse_velocity.pointcloud import PointCloud

    rng = np.random.default_rng(seed)
    E0, N0 = 2628620.0, 1104520.0
    s = rng.uniform(200.0, 800.0, n)  # along the view (m)
    t = rng.uniform(-0.55, 0.55, n) * s  # across (m), fills the horizontal field
    h = 2800.0 - 40.0 + 0.45 * (s - 200.0) + 3.0 * np.sin(t / 7.0) * np.cos(s / 11.0)
    xyz = np.column_stack([E0 + t, N0 + s, h])
    g = (128 + 60 * np.sin(t * 1.7) * np.cos(s * 1.3) + rng.normal(0, 20, n)).clip(0, 255)
    rgb = np.column_stack([g, 0.9 * g, 0.8 * g]).astype(np.uint8)
    spacing = float(np.sqrt(600.0 * 1.1 * 500.0 / n))
    return PointCloud(xyz, rgb), spacing


def make_camera():
    from timelapse_velocity.camera import Camera

    return Camera.from_pose(
        2048,
        1536,
        [2628620.0, 1104520.0, 2800.0],
        0.0,
        8.0,
        0.0,
        focal_px=1600.0,
        dist=[-0.05, 0.01, 0, 0, 0],
    )


def timed(fn, repeats):
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    i = int(np.argsort(walls)[len(walls) // 2])
    return {
        "wall_s_median": round(walls[i], 3),
        "wall_s_min": round(min(walls), 3),
        "wall_s_max": round(max(walls), 3),
        "cpu_s_of_median": round(cpus[i], 3),
        "repeats": repeats,
    }, out


def main(argv=None) -> int:
    from timelapse_velocity.georeference import backproject
    from timelapse_velocity.render import render

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--points", type=float, nargs="+", default=[1, 10, 30], help="cloud sizes in millions"
    )
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--bp-points", type=float, default=2.0, help="millions of pixels")
    a = ap.parse_args(argv)
    cam = make_camera()
    out = {
        "benchmark": "render + backproject",
        "image": [cam.width, cam.height],
        "python": platform.python_version(),
        "numpy": np.__version__,
        "cpu_count": os.cpu_count(),
        "cases": [],
    }
    rendering = None
    for m in a.points:
        n = int(m * 1e6)
        cloud, spacing = make_cloud(n)
        load0 = os.getloadavg()
        res, r = timed(lambda c=cloud, s=spacing: render(c, cam, spacing_m=s), a.repeats)
        res.update(
            {
                "case": "render",
                "points": n,
                "valid_px": int(r.valid.sum()),
                "loadavg_before": [round(v, 2) for v in load0],
                "loadavg_after": [round(v, 2) for v in os.getloadavg()],
            }
        )
        out["cases"].append(res)
        if m == 10 or rendering is None:
            rendering = r
        del cloud
    nb = int(a.bp_points * 1e6)
    rng = np.random.default_rng(1)
    # tracked pixels lie on rendered terrain (the pipeline's grid is masked by rendering.valid)
    vy, vx = np.nonzero(rendering.valid)
    pick = rng.integers(0, len(vx), nb)
    px = np.column_stack([vx[pick], vy[pick]]) + rng.uniform(-0.5, 0.5, (nb, 2))
    load0 = os.getloadavg()
    res, df = timed(lambda: backproject(cam, rendering, px, rmse_px=0.5), a.repeats)
    res.update(
        {
            "case": "backproject",
            "pixels": nb,
            "valid": int(df["valid"].sum()),
            "points_per_s": round(nb / res["wall_s_median"]),
            "loadavg_before": [round(v, 2) for v in load0],
            "loadavg_after": [round(v, 2) for v in os.getloadavg()],
        }
    )
    out["cases"].append(res)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
