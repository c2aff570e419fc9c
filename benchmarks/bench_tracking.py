"""Speed of the classical (KLT) tracker and of stabilisation -> JSON on stdout (and --out).

Figures (each with wall time, process CPU time and the 1/5/15-min load average, since the
machine may be shared):
- ``track_2000x19``: 2000 grid points through 19 frames of 2048x1536, frames already
  decoded (the real Wcam04 frames when ``../shared/real/grabengufer_wcam04`` exists,
  otherwise the sample frames upscaled 2x). Target <= 3 s on 2 cores.
- ``decode_floor_400`` vs ``track_400``: decoding 400 JPEGs of 2048x1536 to grey, and a
  400-frame run = decode + tracking of 400 frames in batches of 19 (overlap 1: 22 batches).
  Measured on ``--frames`` real JPEGs (decoded ``--repeat`` times) and one batch, and
  extrapolated linearly to 400 frames (stated in the JSON). Target: track_400 <= 2x floor.
- ``stabilize_per_frame``: estimate_homographies on the same frames, seconds per frame.

    .venv/bin/python benchmarks/bench_tracking.py --threads 2 --out /tmp/bench_tracking.json
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared/real/grabengufer_wcam04/images"
SAMPLE = ROOT / "sample_data/images"


def _clock():
    return time.perf_counter(), time.process_time()


def _since(t):
    w, c = _clock()
    return {"wall_s": round(w - t[0], 3), "cpu_s": round(c - t[1], 3),
            "loadavg": [round(x, 2) for x in os.getloadavg()]}


def _frames(n: int):
    """n JPEG paths at 2048x1536 (real) or sample paths to upscale; -> (paths, upscale)."""
    if REAL.exists():
        return sorted(REAL.glob("*.jpg"))[:n], 1
    return sorted(SAMPLE.glob("*.jpg"))[:n], 2


def _read(path, up):
    import cv2

    g = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if up != 1:
        g = cv2.resize(g, None, fx=up, fy=up, interpolation=cv2.INTER_CUBIC)
    return g


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=2000)
    ap.add_argument("--frames", type=int, default=19, help="frames per batch (and JPEGs decoded)")
    ap.add_argument("--repeat", type=int, default=3, help="decode passes over the JPEGs")
    ap.add_argument("--threads", type=int, default=2, help="cv2.setNumThreads")
    ap.add_argument("--runs", type=int, default=2, help="tracking runs (the fastest is kept)")
    ap.add_argument("--no-stabilize", action="store_true")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)

    import cv2
    import numpy as np

    from timelapse_velocity.tracking import default_mask, grid_queries, make_tracker

    cv2.setNumThreads(a.threads)
    paths, up = _frames(a.frames)
    if len(paths) < 2:
        print(f"no frames found under {REAL} or {SAMPLE}", file=sys.stderr)
        return 2
    source = "wcam04 real frames" if up == 1 else "sample frames upscaled x2"
    result = {"source": source, "threads": a.threads, "cpu_count": os.cpu_count(),
              "points": a.points, "frames": len(paths)}

    # JPEG decode floor (grey decode, as the tracking stage reads frames)
    t = _clock()
    for _ in range(a.repeat):
        frames = [_read(p, 1) for p in paths]
    dec = _since(t)
    n_dec = a.repeat * len(paths)
    per = dec["wall_s"] / n_dec
    result["decode_per_frame"] = {**dec, "n_decoded": n_dec, "wall_s_per_frame": round(per, 4),
                                  "cpu_s_per_frame": round(dec["cpu_s"] / n_dec, 4)}
    frames = [_read(p, up) for p in paths]
    h, w = frames[0].shape
    result["size"] = f"{w}x{h}"
    mask = default_mask(frames[0])
    q = grid_queries(w, h, a.points, mask=mask)
    result["points"] = int(len(q))

    best = None
    for _ in range(a.runs):
        tracker = make_tracker("klt")
        t = _clock()
        res = tracker.track(frames, q)
        r = _since(t)
        if best is None or r["wall_s"] < best["wall_s"]:
            best = r
    best["valid_fraction"] = round(float(res.valid[1:].mean()), 3)
    best["target_wall_s"] = 3.0
    result["track_2000x19"] = best

    # 400-frame run, extrapolated linearly from one batch of S frames and the decode rate
    s = len(frames)
    n_batches = int(np.ceil((400 - 1) / (s - 1)))
    floor = per * 400
    run400 = floor + n_batches * best["wall_s"]
    result["decode_floor_400"] = {"wall_s": round(floor, 2),
                                  "note": f"extrapolated: {n_dec} decodes of {len(paths)} JPEGs x 400/{n_dec}"}
    result["track_400"] = {"wall_s": round(run400, 2), "ratio_to_floor": round(run400 / floor, 2),
                           "target_ratio": 2.0,
                           "note": f"extrapolated: 400 decodes + {n_batches} batches of {s} frames "
                                   f"(overlap 1) x the measured batch time"}

    if not a.no_stabilize:
        from timelapse_velocity.stabilize import estimate_homographies

        t = _clock()
        df = estimate_homographies(lambda i: frames[i], s, 0, mask=mask)
        r = _since(t)
        r["wall_s_per_frame"] = round(r["wall_s"] / (s - 1), 3)
        r["cpu_s_per_frame"] = round(r["cpu_s"] / (s - 1), 3)
        r["n_ok"] = int(df["ok"].sum())
        r["methods"] = df["method"].value_counts().to_dict()
        result["stabilize"] = r

    text = json.dumps(result, indent=2)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
