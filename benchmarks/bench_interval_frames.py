"""Velocities over several frames (``[kinematics] interval_frames``) on the scene family.

For each finished scene run (a family scene folder with ``truth/``, ``project.toml`` and
``out/``, as ``bench_scenes.py --workdir DIR`` leaves them) and each ``interval_frames`` n
asked for, the run is copied, n is written into the copy's ``[kinematics]`` and only the
kinematics stage is rerun (the same tracks, cameras and back-projection); then the truth
metrics of ``timelapse_velocity.sample.metrics.scene_truth_metrics`` are taken: the
moving-zone median abs error per interval (% of the true median), the share of intervals
within max(0.02 m/day, 20 %), the median direction error, the stable p95 and LoD (m/day)
and the stable p95 of |v| / sigma_v.

    .venv/bin/python benchmarks/bench_interval_frames.py DIR --frames 1,2,4 \
        --out benchmarks/interval_frames.json

DIR is a folder of scene runs (``s2026-*``); the copies go to a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from script_io import emit  # benchmarks/ (the script's folder) is on sys.path

#: metrics reported per scene and n (keys of scene_truth_metrics)
METRICS = (
    "intervals",
    "moving_median_abs_error_pct",
    "intervals_within_share",
    "direction_error_median_deg",
    "stable_p95_m_per_day",
    "lod_m_per_day",
    "stable_p95_of_v_over_sigma_v",
)


def with_interval_frames(toml_text: str, n: int) -> str:
    """``project.toml`` text with ``[kinematics] interval_frames = n`` set."""
    lines = [ln for ln in toml_text.splitlines() if not ln.strip().startswith("interval_frames")]
    text = "\n".join(lines) + "\n"
    if "[kinematics]" in text:
        return text.replace("[kinematics]\n", f"[kinematics]\ninterval_frames = {n}\n", 1)
    return text + f"\n[kinematics]\ninterval_frames = {n}\n"


def rerun_kinematics(run_dir: Path, n: int, work: Path) -> Path:
    """A copy of ``run_dir`` under ``work`` with the kinematics stage rerun at n."""
    dst = work / f"n{n}" / run_dir.name
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(run_dir, dst)
    toml = dst / "project.toml"
    toml.write_text(with_interval_frames(toml.read_text(), n))
    cmd = [sys.executable, "-m", "timelapse_velocity", "run", "project.toml", "-q"]
    subprocess.run([*cmd, "--only", "kinematics", "--force"], cwd=dst, check=True)
    return dst


def main() -> None:
    from timelapse_velocity.sample.metrics import scene_truth_metrics

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path, help="folder of finished scene runs (s2026-*)")
    ap.add_argument("--frames", default="1,2,4", help="comma-separated interval_frames")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    args = ap.parse_args()
    runs = sorted(p for p in args.dir.glob("s*") if (p / "truth").is_dir() and (p / "out").is_dir())
    if not runs:
        sys.exit(f"no finished scene runs (with truth/ and out/) in {args.dir}")
    frames = [int(v) for v in args.frames.split(",")]
    rows = []
    with tempfile.TemporaryDirectory(prefix="tlv_interval_frames_") as tmp:
        for run in runs:
            for n in frames:
                dst = rerun_kinematics(run, n, Path(tmp))
                m = scene_truth_metrics(dst, dst / "out")
                row = {"scene": run.name, "interval_frames": n}
                row.update({k: m.get(k) for k in METRICS})
                rows.append(row)
                print(json.dumps(row), file=sys.stderr)
    text = json.dumps({"runs": str(args.dir), "rows": rows}, indent=1)
    emit(text, args.out)


if __name__ == "__main__":
    main()
