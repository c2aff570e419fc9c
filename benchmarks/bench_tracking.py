"""Speed of the classical (KLT) tracker and of stabilisation -> JSON on stdout (and --out).

Figures (each with wall time, process CPU time and the 1/5/15-min load average, since the
machine may be shared):
- ``track_2000x19``: 2000 grid points through 19 frames of 2048x1536, frames already
  decoded (the real Wcam04 frames when ``../shared/real/grabengufer_wcam04`` exists,
  otherwise the sample frames upscaled 2x). Target <= 3 s on 2 cores.
- ``decode_floor_400`` vs ``track_400``: a real 400-frame run. The 400 frames are the real
  JPEGs in ping-pong order (0..20..0..: neighbours stay a week apart); the floor is decoding
  them once each to grey in one thread with the pipeline's reader
  (``frames.read_image``); the run is the track stage's own work,
  ``tracking_stage.track_batch`` over 23 batches of 19 frames (overlap 1) through
  ``execution.map_batches``: frames decoded inside each batch, tracked, mapped to the
  reference frame, shift-corrected, turned into tracks.parquet rows - in three modes: one
  batch at a time; as the pipeline runs by default (``[compute] threads`` auto: one batch
  per core in threads of one process); on ``--workers`` local processes (process start-up
  included). Target: run <= 2x floor.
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

from script_io import emit  # benchmarks/ (the script's folder) is on sys.path

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared/real/grabengufer_wcam04/images"
SAMPLE = ROOT / "sample_data/images"


def _clock():
    return time.perf_counter(), time.process_time()


def _since(t):
    w, c = _clock()
    return {
        "wall_s": round(w - t[0], 3),
        "cpu_s": round(c - t[1], 3),
        "loadavg": [round(x, 2) for x in os.getloadavg()],
    }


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


def _pingpong(paths, n):
    """n paths 0, 1, .., k-1, k-2, .., 0, 1, ..: consecutive frames stay neighbours."""
    k = len(paths)
    cycle = list(range(k)) + list(range(k - 2, 0, -1))
    return [paths[cycle[i % len(cycle)]] for i in range(n)]


def long_run(paths, queries, n_frames: int, batch: int, workers: int, repeats: int) -> dict:
    """Decode floor and the track stage's batches over n_frames real frames (module doc).

    The machine's speed drifts by +-20 % over minutes (a shared host), so every run is
    compared with the floor at its time, the mean of the floors measured just before and just
    after it: ``repeats`` rounds of the modes, a floor after every run; each mode reports
    the median ratio run / its floor, with all of them."""
    import numpy as np
    import pandas as pd

    from timelapse_velocity.execution import auto_threads, map_batches
    from timelapse_velocity.frames import read_image
    from timelapse_velocity.tracking import batch_ranges
    from timelapse_velocity.tracking_stage import TrackBatch, track_batch

    seq = _pingpong(paths, n_frames)

    def decode_floor():
        time.sleep(2.0)  # after a run on both cores the clock is lower for a while
        t = _clock()
        for p in seq:
            read_image(p, gray=True)
        return _since(t)

    times = pd.date_range("2022-06-06 17:05", periods=n_frames, freq="7D", tz="UTC")
    n = len(queries)
    jobs = []
    for b, (s0, s1) in enumerate(batch_ranges(n_frames, batch, overlap=1)):
        jobs.append(
            TrackBatch(
                index=b,
                paths=[str(p) for p in seq[s0:s1]],
                frames=pd.DataFrame({"frame": np.arange(s0, s1), "time": times[s0:s1]}),
                H=np.repeat(np.eye(3)[None], s1 - s0, axis=0),
                h_ok=np.ones(s1 - s0, bool),
                groups=[("grid", [""] * n, queries)],
                grid_zone=np.full(n, "stable"),
                stable=np.ones(n, bool),
            )
        )
    default = auto_threads(1)
    modes = (
        ("serial", 1, 1),
        (f"threads_{default}", 1, default),
        (f"processes_{workers}", workers, 1),
    )
    decode_floor()  # files in the page cache
    floors, done = [decode_floor()], []
    for _ in range(repeats):
        for label, k, th in modes:
            t = _clock()
            parts = map_batches(track_batch, jobs, workers=k, threads=th)
            r = _since(t)
            floors.append(decode_floor())
            done.append(
                (
                    label,
                    {
                        **r,
                        "rows": sum(len(p) for p in parts),
                        "valid": float(np.mean([p["valid"].mean() for p in parts])),
                    },
                )
            )
    runs = {label: [] for label, _, _ in modes}
    for i, (label, r) in enumerate(done):
        # the floor at the time of the run: the mean of the floors just before and after it
        f = 0.5 * (floors[i]["wall_s"] + floors[i + 1]["wall_s"])
        runs[label].append({**r, "floor_s": round(f, 3), "ratio": r["wall_s"] / f})
    fw = [f["wall_s"] for f in floors]
    out = {
        "decode_floor_400": {
            "wall_s": round(float(np.median(fw)), 3),
            "cpu_s": round(float(np.median([f["cpu_s"] for f in floors])), 3),
            "loadavg": floors[-1]["loadavg"],
            "frames": n_frames,
            "runs": len(floors),
            "all_wall_s": fw,
            "how": "frames.read_image(gray=True), one thread, each frame "
            "once; measured before the first run and after each "
            "run, 2 s after the last work; a run's floor is the mean "
            "of the two around it",
        }
    }
    for label, k, th in modes:
        rs = runs[label]
        ratios = [round(r["ratio"], 2) for r in rs]
        out[f"track_400_{label}"] = {
            "wall_s": round(float(np.median([r["wall_s"] for r in rs])), 3),
            "cpu_s": round(float(np.median([r["cpu_s"] for r in rs])), 3),
            "loadavg": rs[-1]["loadavg"],
            "batches": len(jobs),
            "rows": rs[-1]["rows"],
            "valid_fraction": round(rs[-1]["valid"], 3),
            "ratio_to_floor": round(float(np.median([r["ratio"] for r in rs])), 2),
            "all_ratios": ratios,
            "all_wall_s": [r["wall_s"] for r in rs],
            "floors_s": [r["floor_s"] for r in rs],
            "target_ratio": 2.0,
            "pipeline_default": th == default and k == 1,
            "cpu_note": "cpu_s counts this process only" if k > 1 else "",
        }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=2000)
    ap.add_argument("--frames", type=int, default=19, help="frames per batch (and JPEGs decoded)")
    ap.add_argument("--repeat", type=int, default=3, help="decode passes over the JPEGs")
    ap.add_argument("--threads", type=int, default=2, help="cv2.setNumThreads")
    ap.add_argument("--runs", type=int, default=2, help="tracking runs (the fastest is kept)")
    ap.add_argument("--no-stabilize", action="store_true")
    ap.add_argument("--run-frames", type=int, default=400, help="frames of the long run (0: skip)")
    ap.add_argument("--workers", type=int, default=2, help="local processes of the long run")
    ap.add_argument(
        "--run-repeats",
        type=int,
        default=5,
        help="rounds of the long run's modes (a floor after every run)",
    )
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)

    import cv2

    from timelapse_velocity.tracking import default_mask, grid_queries, make_tracker

    cv2.setNumThreads(a.threads)
    paths, up = _frames(a.frames)
    if len(paths) < 2:
        print(f"no frames found under {REAL} or {SAMPLE}", file=sys.stderr)
        return 2
    source = "wcam04 real frames" if up == 1 else "sample frames upscaled x2"
    result = {
        "source": source,
        "threads": a.threads,
        "cpu_count": os.cpu_count(),
        "points": a.points,
        "frames": len(paths),
    }

    # JPEG decode floor (grey decode, as the tracking stage reads frames)
    t = _clock()
    for _ in range(a.repeat):
        frames = [_read(p, 1) for p in paths]
    dec = _since(t)
    n_dec = a.repeat * len(paths)
    per = dec["wall_s"] / n_dec
    result["decode_per_frame"] = {
        **dec,
        "n_decoded": n_dec,
        "wall_s_per_frame": round(per, 4),
        "cpu_s_per_frame": round(dec["cpu_s"] / n_dec, 4),
    }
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

    if a.run_frames:
        result.update(long_run(paths, q, a.run_frames, len(frames), a.workers, a.run_repeats))
    result["track_2000x19"]["per_point_frame_us"] = round(
        1e6 * best["cpu_s"] / (result["points"] * (len(frames) - 1)), 2
    )

    if not a.no_stabilize:
        from timelapse_velocity.stabilize import estimate_homographies

        t = _clock()
        s = len(frames)
        df = estimate_homographies(lambda i: frames[i], s, 0, mask=mask)
        r = _since(t)
        r["wall_s_per_frame"] = round(r["wall_s"] / (s - 1), 3)
        r["cpu_s_per_frame"] = round(r["cpu_s"] / (s - 1), 3)
        r["n_ok"] = int(df["ok"].sum())
        r["methods"] = df["method"].value_counts().to_dict()
        result["stabilize"] = r

    text = json.dumps(result, indent=2)
    emit(text, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
