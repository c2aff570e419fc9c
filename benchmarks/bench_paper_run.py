"""Paper-sized end-to-end benchmark (issue #7): the whole pipeline on a synthetic scene the
size of the paper's (Hendrickx et al.): 20 frames of 2048x1536, 2025 grid points, batches of
S = 19 frames, a UAV cloud of about 10 million points, SIFT registration with 3 iterations.

The scene (``timelapse_velocity.sample.scene.make_paper_scene``) is generated once, untimed, and
cached outside the repository under ``${TLV_BENCH_CACHE:-~/.cache/timelapse-velocity/bench}/
paper_scene_seed<seed>_<key>``; the key hashes the scene's parameters and the generator's
source, so a changed generator makes a new scene and reruns reuse the old one. Each run copies
the scene to a fresh folder and runs the real command line (``timelapse-velocity run
project.toml -q``, i.e. ``timelapse_velocity.cli.main``) in a child process, and reports:

- wall time and CPU time (user + system, ``os.wait4``) of the child, the 1/5/15-min load
  average before and after;
- the child's peak RSS (VmHWM of /proc/self/status, read as ``main`` returns; ``ru_maxrss``
  next to it);
- seconds per stage (``out/work/state/<stage>.json``), the track stage's share apart (the
  tracker is being rewritten separately);
- accuracy sanity numbers against the scene's truth (registration RMSE, camera errors,
  moving-zone median velocity vs truth, stable-zone LoD), so a fast but wrong run fails;
- the check against the target: wall <= 120 s on the 2-core machine.

    .venv/bin/python benchmarks/bench_paper_run.py --runs 1 --out /tmp/paper.json
    .venv/bin/python benchmarks/bench_paper_run.py --generate-only      # build the cache
    .venv/bin/python benchmarks/bench_paper_run.py --scale 0.25 --n-frames 6   # smoke test

JSON on stdout (and in ``--out``); progress on stderr.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_scenes import set_matcher  # noqa: E402  (benchmarks/bench_scenes.py)
from childproc import run_timed, stats  # noqa: E402  (benchmarks/childproc.py)

TARGET_WALL_S = 120.0
#: accuracy sanity limits (a run outside them fails the benchmark whatever its speed)
MAX_RMSE_PX = 2.0
MAX_MEDIAN_ERROR_PCT = 25.0  # the demo's criterion for the sample scene
#: generator modules whose source is part of the cache key
GENERATOR_SOURCES = (
    "sample/scene.py",
    "sample/outputs.py",
    "sample/render.py",
    "sample/terrain.py",
    "camera.py",
)

CHILD = (
    "import sys; from pathlib import Path; from timelapse_velocity.cli import main; "
    "rc = main(sys.argv[2:]); "
    "hwm = [l for l in Path('/proc/self/status').read_text().splitlines() "
    "if l.startswith('VmHWM:')]; "
    "Path(sys.argv[1]).write_text(hwm[0].split()[1] if hwm else ''); sys.exit(rc)"
)


def loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def log(msg: str) -> None:
    print(f"[paper_run] {msg} (load {loadavg()})", file=sys.stderr, flush=True)


def cache_root() -> Path:
    env = os.environ.get("TLV_BENCH_CACHE")
    return (
        Path(env).expanduser() if env else Path.home() / ".cache" / "timelapse-velocity" / "bench"
    )


def scene_key(seed: int, kwargs: dict) -> dict:
    """What the cached scene depends on: its parameters and the generator's source."""
    import timelapse_velocity

    pkg = Path(timelapse_velocity.__file__).resolve().parent
    h = hashlib.sha256()
    for name in GENERATOR_SOURCES:
        h.update(name.encode() + b"\0" + (pkg / name).read_bytes())
    key = {"seed": seed, "kwargs": kwargs, "generator_sha256": h.hexdigest()}
    key["key"] = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]
    return key


def ensure_scene(seed: int, scale: float, n_frames: int | None, root: Path) -> tuple[Path, dict]:
    """The cached scene folder (generated when missing) -> (folder, its summary)."""
    from timelapse_velocity.sample.scene import make_paper_scene, paper_scene_kwargs

    kwargs = paper_scene_kwargs(scale, n_frames)
    key = scene_key(seed, kwargs)
    tag = "" if scale == 1.0 and n_frames is None else f"_x{scale:g}_f{kwargs['n_frames']}"
    folder = root / f"paper_scene_seed{seed}{tag}_{key['key']}"
    done = folder / "scene_key.json"
    if done.is_file():
        log(f"reusing cached scene {folder}")
        return folder, {"generated": False, "generate_s": None, **key}
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=folder.name + ".tmp-", dir=root))
    log(f"generating scene {kwargs} into {folder} (untimed; several minutes at full size)")
    t0 = time.perf_counter()
    make_paper_scene(tmp, seed=seed, scale=scale, n_frames=n_frames)
    gen_s = round(time.perf_counter() - t0, 1)
    (tmp / "scene_key.json").write_text(json.dumps({**key, "generate_s": gen_s}, indent=1) + "\n")
    if folder.exists():  # an incomplete folder of an earlier, killed generation
        shutil.rmtree(folder)
    os.chmod(tmp, 0o755)  # mkdtemp makes it private
    os.replace(tmp, folder)
    log(f"scene generated in {gen_s} s")
    return folder, {"generated": True, "generate_s": gen_s, **key}


def scene_info(folder: Path) -> dict:
    import tomllib

    import laspy

    scene = json.loads((folder / "truth" / "scene.json").read_text())
    toml = tomllib.loads((folder / "project.toml").read_text())
    with laspy.open(str(folder / "uav_2022.laz")) as f:
        n_points = int(f.header.point_count)
    images = sorted((folder / "images").glob("*.jpg"))
    return {
        "frames": len(images),
        "width": scene["width"],
        "height": scene["height"],
        "cloud_points": n_points,
        "uav_spacing_m": scene.get("uav", {}).get("spacing_m"),
        "laz_mb": round((folder / "uav_2022.laz").stat().st_size / 2**20, 1),
        "images_mb": round(sum(p.stat().st_size for p in images) / 2**20, 1),
        "grid_points": toml["tracking"]["grid_points"],
        "batch_frames": toml["tracking"]["batch_frames"],
        "matcher": toml["registration"]["matcher"],
        "iterations": toml["registration"]["iterations"],
        "true_median_velocity_m_per_day": scene.get("true_median_velocity_m_per_day"),
    }


def code_sha256() -> str:
    """Hash of the package's Python sources (the tracker is edited in place: runs with
    different code must be told apart)."""
    import timelapse_velocity

    pkg = Path(timelapse_velocity.__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(pkg.rglob("*.py")):
        h.update(str(f.relative_to(pkg)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:12]


def fresh_copy(scene: Path, dest: Path) -> Path:
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(scene, dest, ignore=shutil.ignore_patterns("out", "scene_key.json"))
    return dest / "project.toml"


def run_cli(toml: Path, peak_file: Path, timeout: float, workers: int | None) -> dict:
    """``timelapse-velocity run TOML -q`` in a child: wall, CPU (wait4), VmHWM, rc."""
    cmd = [sys.executable, "-c", CHILD, str(peak_file), "run", str(toml), "-q"]
    if workers:
        cmd += ["--workers", str(workers)]
    peak_file.unlink(missing_ok=True)
    la0 = loadavg()
    r = run_timed(cmd, timeout, ROOT)
    rc, wall, ru, tail = r["rc"], r["wall_s"], r["rusage"], r["stderr_tail"]
    txt = peak_file.read_text().strip() if peak_file.exists() else ""
    return {
        "rc": rc,
        "wall_s": round(wall, 3),
        "cpu_s": round(ru.ru_utime + ru.ru_stime, 2),
        "user_s": round(ru.ru_utime, 2),
        "sys_s": round(ru.ru_stime, 2),
        "peak_rss_mb": round(int(txt) / 1024, 1) if txt else None,
        "ru_maxrss_mb": round(ru.ru_maxrss / 1024, 1),
        "loadavg_before": la0,
        "loadavg_after": loadavg(),
        "stderr_tail": tail if rc != 0 else "",
    }


def stage_seconds(out_dir: Path) -> dict:
    res = {}
    for f in sorted((out_dir / "work" / "state").glob("*.json")):
        res[f.stem] = json.loads(f.read_text()).get("seconds")
    return res


def accuracy(scene: Path, out_dir: Path) -> dict:
    from timelapse_velocity.sample.demo import compare_with_truth

    c = compare_with_truth(scene, out_dir)
    keys = (
        "rmse_px",
        "rotation_error_deg",
        "centre_error_m",
        "focal_error_pct",
        "median_moving_m_per_day",
        "true_median_moving_m_per_day",
        "median_error_pct",
        "median_abs_error_m_per_day",
        "n_moving_velocities",
        "lod_m_per_day",
    )
    res = {k: (round(float(c[k]), 5) if isinstance(c.get(k), float) else c.get(k)) for k in keys}
    cam = json.loads((out_dir / "camera.json").read_text())
    for k in ("n_matches", "n_inliers", "converged"):
        if k in cam:
            res[k] = cam[k]
    keep = (
        "matches",
        "dense_matches",
        "inliers",
        "rmse_px",
        "rotation_change_deg",
        "centre_change_m",
        "seconds",
        "converged",
    )
    res["iterations"] = [
        {k: (round(v, 5) if isinstance(v, float) else v) for k, v in it.items() if k in keep}
        for it in cam.get("iterations", [])
    ]
    ok_rmse = res["rmse_px"] is not None and res["rmse_px"] <= MAX_RMSE_PX
    ok_vel = (
        res["median_error_pct"] is not None
        and abs(res["median_error_pct"]) <= MAX_MEDIAN_ERROR_PCT
        and (res["n_moving_velocities"] or 0) > 0
    )
    res.update(
        limits={"rmse_px": MAX_RMSE_PX, "abs_median_error_pct": MAX_MEDIAN_ERROR_PCT},
        pass_=bool(ok_rmse and ok_vel),
    )
    res["pass"] = res.pop("pass_")
    return res


def batches(toml: Path) -> list:
    """The track stage's batches of this project ((start, stop) over the usable frames)."""
    import pandas as pd

    from timelapse_velocity.config import load_project
    from timelapse_velocity.tracking import batch_ranges

    project = load_project(toml)
    frames = pd.read_parquet(project.work_dir / "frames.parquet")
    usable = int((frames["frame"] >= 0).sum())  # as pipeline.artifacts.load_frames
    return [
        list(r)
        for r in batch_ranges(
            usable, project.tracking.batch_frames, overlap=project.tracking.batch_overlap
        )
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=1, help="repeated runs (default 1: a run is long)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--scale",
        type=float,
        default=1.0,
        help="image sides x scale, cloud x scale^2 (smoke tests; 1 = paper size)",
    )
    ap.add_argument("--n-frames", type=int, default=None, help="fewer frames (smoke tests)")
    ap.add_argument(
        "--cache",
        type=Path,
        default=None,
        help="scene cache (default $TLV_BENCH_CACHE or ~/.cache/timelapse-velocity/bench)",
    )
    ap.add_argument(
        "--workdir",
        type=Path,
        default=None,
        help="where the fresh copies run (default: a temporary folder, removed)",
    )
    ap.add_argument("--workers", type=int, default=None, help="pass --workers N to the run")
    ap.add_argument("--matcher", help="[registration] matcher of the runs (default: the scene's)")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per run")
    ap.add_argument("--generate-only", action="store_true", help="build the cached scene, exit")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    a = ap.parse_args(argv)

    la_start = loadavg()
    scene, gen = ensure_scene(a.seed, a.scale, a.n_frames, a.cache or cache_root())
    info = scene_info(scene)
    if a.matcher:
        info["matcher"] = a.matcher
    result = {
        "scene": {
            "folder": str(scene),
            **info,
            **{k: gen[k] for k in ("generated", "generate_s", "key")},
        },
        "cpu_count": os.cpu_count(),
        "loadavg_start": la_start,
        "env": {
            k: os.environ.get(k)
            for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS")
        },
        "target_wall_s": TARGET_WALL_S,
        "runs": [],
    }
    if a.generate_only:
        print(json.dumps(result, indent=1))
        return 0
    with tempfile.TemporaryDirectory(prefix="tlv_paper_") as td:
        work = a.workdir or Path(td)
        work.mkdir(parents=True, exist_ok=True)
        for i in range(a.runs):
            toml = fresh_copy(scene, work / "paper_scene")
            if a.matcher:
                set_matcher(toml, a.matcher)
            log(f"run {i + 1}/{a.runs}: timelapse-velocity run {toml} -q")
            code = code_sha256()
            r = run_cli(toml, work / f"peak_{i}.txt", a.timeout, a.workers)
            r["code_sha256"] = [code, code_sha256()]  # before, after
            out_dir = toml.parent / "out"
            r["stage_seconds"] = stage_seconds(out_dir)
            if r["rc"] == 0:
                r["batches"] = batches(toml)
                r["accuracy"] = accuracy(toml.parent, out_dir)
            log(
                f"run {i + 1}: rc {r['rc']}, wall {r['wall_s']} s, cpu {r['cpu_s']} s, "
                f"peak RSS {r['peak_rss_mb']} MiB, stages {r['stage_seconds']}"
            )
            result["runs"].append(r)
    ok = [r for r in result["runs"] if r["rc"] == 0]
    if ok:
        walls = [r["wall_s"] for r in ok]
        med = sorted(ok, key=lambda r: r["wall_s"])[(len(ok) - 1) // 2]  # the median run
        stages = sorted({k for r in ok for k in r["stage_seconds"]})
        result["wall_s"] = stats(walls)
        result["cpu_s"] = stats([r["cpu_s"] for r in ok])
        result["peak_rss_mb"] = stats([r["peak_rss_mb"] for r in ok if r["peak_rss_mb"]], "MiB")
        result["stage_seconds"] = {
            s: stats([r["stage_seconds"].get(s, 0.0) for r in ok]) for s in stages
        }
        track = statistics.median(r["stage_seconds"].get("track", 0.0) for r in ok)
        total = statistics.median(sum(r["stage_seconds"].values()) for r in ok)
        result["track_share"] = round(track / max(statistics.median(walls), 1e-9), 3)
        result["wall_outside_track_s"] = round(
            statistics.median(r["wall_s"] - r["stage_seconds"].get("track", 0.0) for r in ok), 2
        )
        result["stages_sum_s"] = round(total, 2)
        result["startup_and_overhead_s"] = round(
            statistics.median(r["wall_s"] - sum(r["stage_seconds"].values()) for r in ok), 2
        )
        result["accuracy"] = med.get("accuracy")
        result["batches"] = med.get("batches")
        result["loadavg"] = med["loadavg_before"]
        codes = {c for r in result["runs"] for c in r["code_sha256"]}
        result["same_code_all_runs"] = len(codes) == 1
        if len(codes) > 1:
            log(f"warning: the package's sources changed during the runs ({sorted(codes)})")
        result["pass_time"] = result["wall_s"]["median"] <= TARGET_WALL_S
        result["pass_accuracy"] = all(r.get("accuracy", {}).get("pass", False) for r in ok)
        result["pass"] = bool(
            result["pass_time"] and result["pass_accuracy"] and len(ok) == len(result["runs"])
        )
    else:
        result["error"] = f"no run succeeded: {result['runs'][-1] if result['runs'] else 'none'}"
        result["pass"] = False
    result["loadavg_end"] = loadavg()
    text = json.dumps(result, indent=1, default=str)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text + "\n")
    print(text)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
