"""Benchmark: resection with 80 % outliers (synthetic) and on the real Wcam04 pairs.

Synthetic: the scenes of ``tests/resection_scenes.py`` (random camera, focal 600-3000 px,
1024x768 or 2048x1536, ground at 100-1500 m, 1500 pairs of which 20 % are true with
0.3-0.5 px noise; outliers half uniform, half nearest-point 3D 15-150 px off), with and
without an approximate camera (+-20 m, +-3 deg, +-8 % focal). Per seed: RMS and p95 (px)
of the true inliers projected by the returned vs the true camera, inlier recall and
precision, focal error, centre error, wall seconds. Real: the Wcam04 pairs of
``tests/test_resection_ransac.py::wcam04_pairs_mostly_wrong`` (~18 % fit), no approximate
camera, several seeds: centre / focal error and their spread.

    PYTHONPATH=core python benchmarks/bench_resection.py [--seeds 300-309] [--real-seeds 5]

Prints one JSON object; the machine may be shared (load average included).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

TESTS = Path(__file__).resolve().parents[1] / "tests"
sys.path.insert(0, str(TESTS))


def synthetic(seeds):
    from resection_scenes import approximate_camera, outlier_scene

    from timelapse_velocity.resection import resect

    rows = []
    for with_approx in (False, True):
        for seed in seeds:
            sc = outlier_scene(seed)
            approx = approximate_camera(sc.camera, seed) if with_approx else None
            t0 = time.perf_counter()
            res = resect(
                sc.px, sc.xyz, approx, width=sc.camera.width, height=sc.camera.height, seed=seed
            )
            dt = time.perf_counter() - t0
            X = sc.xyz[sc.inlier]
            e = np.linalg.norm(res.camera.project(X)[0] - sc.camera.project(X)[0], axis=1)
            rows.append(
                {
                    "seed": seed,
                    "approx": with_approx,
                    "size": [sc.camera.width, sc.camera.height],
                    "focal_true_px": round(sc.camera.focal_px, 1),
                    "rms_px": round(float(np.sqrt(np.mean(e**2))), 3),
                    "p95_px": round(float(np.percentile(e, 95)), 3),
                    "recall": round(float(np.mean(res.inliers[sc.inlier])), 4),
                    "precision": round(float(np.mean(sc.inlier[res.inliers])), 4),
                    "focal_err_rel": float(f"{res.camera.focal_px / sc.camera.focal_px - 1:.2e}"),
                    "centre_err_m": round(float(np.linalg.norm(res.camera.C - sc.camera.C)), 3),
                    "seconds": round(dt, 2),
                }
            )
    return rows


def real(n_seeds):
    import pytest
    from test_resection_ransac import WCAM04_CENTRE, wcam04_pairs_mostly_wrong

    from timelapse_velocity.resection import resect

    try:
        px, xyz = wcam04_pairs_mostly_wrong()
    except pytest.skip.Exception as exc:
        return {"skipped": str(exc)}
    out = []
    for seed in range(n_seeds):
        t0 = time.perf_counter()
        res = resect(px, xyz, None, width=2048, height=1536, ransac_px=2.0, seed=seed)
        out.append(
            {
                "seed": seed,
                "centre": res.camera.C.round(4).tolist(),
                "centre_err_m": round(float(np.linalg.norm(res.camera.C - WCAM04_CENTRE)), 3),
                "focal_px": round(res.camera.focal_px, 3),
                "inlier_share": round(float(res.inliers.mean()), 4),
                "rmse_px": round(res.rmse_px, 3),
                "seconds": round(time.perf_counter() - t0, 2),
            }
        )
    C = np.array([r["centre"] for r in out])
    f = np.array([r["focal_px"] for r in out])
    return {
        "pairs": len(px),
        "runs": out,
        "centre_spread_m": float(np.ptp(C, axis=0).max()),
        "focal_spread_px": float(np.ptp(f)),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="300-309", help="a-b or comma list")
    ap.add_argument("--real-seeds", type=int, default=5)
    a = ap.parse_args()
    if "-" in a.seeds:
        lo, hi = map(int, a.seeds.split("-"))
        seeds = list(range(lo, hi + 1))
    else:
        seeds = [int(s) for s in a.seeds.split(",")]
    load0 = os.getloadavg()
    rows = synthetic(seeds)
    result = {
        "synthetic": rows,
        "synthetic_worst_rms_px": max(r["rms_px"] for r in rows),
        "synthetic_min_recall": min(r["recall"] for r in rows),
        "real_wcam04": real(a.real_seeds),
        "loadavg": [load0, os.getloadavg()],
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
