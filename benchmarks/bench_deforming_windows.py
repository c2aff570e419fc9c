"""Benchmark: the KLT tracker's error on moving ground with and without deforming windows.

On family scenes with truth (folders as ``bench_scenes.py --workdir DIR`` leaves them), the
raw frames of each scene are tracked as one batch from a dense grid (every ``--step`` px,
the frame-0 pixels whose material stays visible), with the default options and with
``strain_neighbours = 0`` (square windows). Moving points: true displacement by the last
frame, less the median (camera) displacement, above 3 px. Per scene and mode: the median
position error per frame (px, tracked vs the material's true position,
``sample.scene.true_pixel_tracks``), the median error of the weekly steps (both ends
observed), and the share of moving points observed in the last frame; once per scene the
step error of a plain OpenCV LK of the previous frame's window started at the true
position (the matching noise floor of one step).

    .venv/bin/python benchmarks/bench_deforming_windows.py DIR [DIR ...] [--out FILE]

Each DIR is a scene folder or a folder of them (``s*``); prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from timelapse_velocity.sample.scene import true_pixel_tracks
from timelapse_velocity.tracking import make_tracker
from timelapse_velocity.tracking.brightness import normalize_frame

sys.path.insert(0, str(Path(__file__).resolve().parent))
from script_io import emit, scene_dirs  # noqa: E402  (benchmarks/script_io.py)

MODES = {"deforming": {}, "square": {"strain_neighbours": 0}}


def _median(v) -> float:
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    return round(float(np.median(v)), 3) if v.size else float("nan")


def scene_errors(scene: Path, step: int) -> dict:
    """The figures of one scene (module docstring)."""
    files = sorted((scene / "images").glob("*.jpg"))
    frames = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    h, w = frames[0].shape
    g = np.mgrid[step : h - step : step, step : w - step : step].reshape(2, -1).T[:, ::-1]
    g = g.astype(float)
    true = true_pixel_tracks(scene, g, 0, range(len(frames)))
    keep = np.isfinite(true).all(axis=(0, 2))
    g, true = g[keep], true[:, keep]
    d = true[-1] - g
    moving = np.linalg.norm(d - np.median(d, axis=0), axis=1) > 3
    out = {
        "scene": scene.name,
        "frames": len(frames),
        "points": len(g),
        "moving": int(moving.sum()),
    }
    true_step = np.diff(true, axis=0)
    for name, opts in MODES.items():
        res = make_tracker("klt", **opts).track(frames, g)
        err = np.where(res.valid, np.linalg.norm(res.xy - true, axis=2), np.nan)
        both = res.valid[1:] & res.valid[:-1]
        step_err = np.linalg.norm(np.diff(res.xy, axis=0) - true_step, axis=2)
        out[name] = {
            "position_error_px_by_frame": [_median(err[t, moving]) for t in range(1, len(frames))],
            "step_error_px": _median(np.where(both, step_err, np.nan)[:, moving]),
            "stable_step_error_px": _median(np.where(both, step_err, np.nan)[:, ~moving]),
            "moving_observed_last": round(float(res.valid[-1, moving].mean()), 3),
        }
    norm = [normalize_frame(f, "local", 15) for f in frames]
    floor = []
    for t in range(1, len(frames)):
        p0 = true[t - 1, moving].astype(np.float32).reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(
            norm[t - 1], norm[t], p0, None, winSize=(21, 21), maxLevel=2, criteria=(3, 30, 0.01)
        )
        e = np.linalg.norm(p1.reshape(-1, 2) - p0.reshape(-1, 2) - true_step[t - 1, moving], axis=1)
        floor.append(_median(e[st.ravel() > 0]))
    out["lk_from_truth_step_error_px_by_interval"] = floor
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path)
    ap.add_argument("--step", type=int, default=12, help="grid step (px, default 12)")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    a = ap.parse_args(argv)
    rows = []
    for scene in scene_dirs(a.dirs):
        rows.append(scene_errors(scene, a.step))
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    body = ",\n  ".join(json.dumps(r) for r in rows)  # one scene a line
    text = f'{{"step_px": {a.step}, "rows": [\n  {body}\n]}}'
    emit(text, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
