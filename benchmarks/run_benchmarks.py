"""The benchmark suite (``make bench``): measures on this machine, writes
``benchmarks/results.json`` and a readable ``benchmarks/RESULTS.md``.

Figures (each the median of repeated runs with min..max, and the 1/5/15-min load average
when it was taken — on a shared machine the numbers are pessimistic):

- ``scan``: list + time-stamp + weekly schedule of 50,000 empty image files (target <= 10 s)
- ``render``: render 1, 10, 30 million synthetic points at 2048x1536 (target 10 M <= 3 s)
- ``backproject``: georeference.backproject throughput (target >= 2 M points/s)
- ``registration``: one sift iteration of register_camera on the sample scene
- ``end_to_end``: the sample scene, whole pipeline in a subprocess: wall time, peak RSS
- ``paper_run``: benchmarks/bench_paper_run.py, the paper-sized scene (20 frames of
  2048x1536, 2025 points, ~10 M cloud points) through ``timelapse-velocity run`` in a child:
  wall, CPU, peak RSS, seconds per stage, accuracy vs truth (target <= 120 s); merged. The
  scene is generated once (~4 min, untimed) and cached under ``$TLV_BENCH_CACHE``
- ``scenes``: benchmarks/bench_scenes.py, the synthetic scene family (>= 10 scenes of other
  cameras, ranges, views, light and timing) end to end with the default config, per matcher:
  completed, camera and ground-reprojection errors against the truth, register seconds,
  moving-zone velocity errors, stable LoD; merged (``bench_scenes.py --merge`` also merges)
- ``tracking``: benchmarks/bench_tracking.py (KLT throughput, JPEG-decode floor), merged
- ``pips2``: benchmarks/bench_pips2.py (PIPs++ on CPU, small settings), merged
- ``scaling``: the track-stage batch loop over 100/400/1600 frames of a synthetic 320x240
  sequence: time (fitted exponent) and peak RSS per length, one fresh process each
- ``dask``: the sample scene's track stage serial (one batch at a time), with the default
  batches in threads, on 2 local processes, and on a dask.distributed LocalCluster with 1
  and 2 workers (loopback)

    .venv/bin/python benchmarks/run_benchmarks.py            # full, about 10 minutes
    .venv/bin/python benchmarks/run_benchmarks.py --quick    # fewer repeats and sizes
    .venv/bin/python benchmarks/run_benchmarks.py --only render,scan
    .venv/bin/python benchmarks/run_benchmarks.py --only paper_run --merge   # keep the rest
    .venv/bin/python benchmarks/run_benchmarks.py --only scenes --quick --merge  # not by default
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from childproc import stats  # noqa: E402  (benchmarks/childproc.py)

SAMPLE = ROOT / "sample_data"
#: run order: the subprocess benchmarks first, while this process is still small (a child's
#: ru_maxrss starts at the parent's RSS at fork time; bench_tracking/bench_pips2 report it)
SECTIONS = (
    "scan",
    "tracking",
    "pips2",
    "scaling",
    "end_to_end",
    "paper_run",
    "scenes",
    "registration",
    "dask",
    "render",
    "backproject",
)
#: sections run only when named in --only (hours: the scene family with LightGlue)
ON_REQUEST = ("scenes",)


# ----------------------------------------------------------------------------- helpers


def loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def peak_rss_mb() -> float:
    """Peak resident memory of this process (MiB): VmHWM of /proc/self/status.

    Not ``ru_maxrss``: on Linux a child's ru_maxrss starts at its parent's RSS at fork time
    (the high-water mark survives exec), which would charge the benchmark runner's own
    memory to every child.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def timed(fn, repeats: int, setup=None) -> tuple[dict, list]:
    """Run ``fn(setup())`` ``repeats`` times -> (stats of wall seconds + load, results)."""
    times, cpus, out, loads = [], [], [], []
    for _ in range(repeats):
        arg = setup() if setup else None
        loads.append(loadavg())
        t0, c0 = time.perf_counter(), time.process_time()
        out.append(fn(arg) if setup else fn())
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    s = stats(times)
    s["loadavg"] = loads[len(loads) // 2]
    s["cpu_s_median"] = round(statistics.median(cpus), 4)
    return s, out


def run_child(args: list[str], timeout: float) -> tuple[dict | None, dict]:
    """Run a subprocess -> (its JSON stdout or None, {wall_s, maxrss_mb, rc, stderr_tail})."""
    t0 = time.perf_counter()
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
        return None, {
            "rc": "timeout",
            "wall_s": round(time.perf_counter() - t0, 2),
            "stderr_tail": (err or "")[-500:],
        }
    wall = time.perf_counter() - t0
    info = {"rc": p.returncode, "wall_s": round(wall, 3), "stderr_tail": (err or "")[-500:]}
    try:
        return json.loads(out), info
    except json.JSONDecodeError:
        info["stdout_tail"] = (out or "")[-500:]
        return None, info


def run_measured(args: list[str], timeout: float) -> dict:
    """Run a command; wall time and CPU time of that one process (os.wait4)."""
    from childproc import run_timed

    r = run_timed(args, timeout, ROOT)
    if r["rc"] == "timeout":
        return {"rc": "timeout", "wall_s": round(r["wall_s"], 2)}
    ru = r["rusage"]
    return {
        "rc": r["rc"],
        "wall_s": r["wall_s"],
        "cpu_s": round(ru.ru_utime + ru.ru_stime, 2),
        "stderr_tail": r["stderr_tail"][-500:],
    }


def scene_copy(dest: Path) -> Path:
    """A fresh copy of the sample scene (without outputs) -> its project.toml."""
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(SAMPLE, dest, ignore=shutil.ignore_patterns("out"))
    return dest / "project.toml"


# ----------------------------------------------------------------------------- sections


def bench_scan(cfg, tmp: Path) -> dict:
    from timelapse_velocity.frames import list_images, scan_times, select_schedule

    n = 50_000
    d = tmp / "scan"
    d.mkdir()
    t0 = dt.datetime(2015, 1, 1, 0, 5, 3)
    for i in range(n):
        name = (t0 + dt.timedelta(minutes=105 * i)).strftime(
            "m%y%m%d%H%M%S"
        ) + f"{i % 1000:03d}.jpg"
        os.close(os.open(d / name, os.O_CREAT | os.O_WRONLY, 0o644))

    def once():
        paths = list_images(d, "*.jpg")
        df = scan_times(paths, timestamp="filename", fmt="m%y%m%d%H%M%S", timezone="Europe/Zurich")
        sel = select_schedule(df["time"], every=dt.timedelta(days=7), time_of_day=dt.time(12))
        return int(df["time"].notna().sum()), int(sel.sum())

    s, out = timed(once, cfg["repeats"])
    shutil.rmtree(d)
    return {
        "files": n,
        "parsed": out[0][0],
        "selected_weekly": out[0][1],
        "seconds": s,
        "target_s": 10.0,
        "pass": s["median"] <= 10.0,
    }


def synthetic_cloud(n: int, seed: int = 0):
    """A wavy slope of ``n`` coloured points (LV95 coordinates) in front of :func:`bench_camera`."""
    import numpy as np

    from timelapse_velocity.pointcloud import PointCloud

    rng = np.random.default_rng(seed)
    x = rng.uniform(-500, 500, n)
    y = rng.uniform(120, 1200, n)
    z = 5 * np.sin(x / 40) * np.cos(y / 55)
    xyz = np.column_stack([2628000.0 + x, 1104000.0 + y, z])
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    return PointCloud(xyz, rgb)


def bench_camera(width=2048, height=1536):
    from timelapse_velocity.camera import Camera

    return Camera.from_pose(
        width,
        height,
        [2628000.0, 1104000.0, 150.0],
        0.0,
        -20.0,
        0.0,
        focal_px=1800.0 * width / 2048,
    )


def bench_render(cfg, tmp: Path) -> dict:
    from timelapse_velocity.render import render

    cam = bench_camera()
    res = {
        "size": "2048x1536",
        "note": "cloud.spacing() computed once before timing (cached "
        "on the cloud, as across registration iterations)",
    }
    for millions in cfg["render_millions"]:
        cloud = synthetic_cloud(int(millions * 1e6))
        cloud.spacing()
        reps = cfg["repeats"] if millions <= 10 else max(1, cfg["repeats"] - 1)
        s, out = timed(lambda c=cloud: render(c, cam), reps)
        res[f"{millions:g}M"] = {
            "seconds": s,
            "valid_fraction": round(float(out[0].valid.mean()), 3),
        }
        del cloud, out
    if "10M" in res:
        res["target_10M_s"] = 3.0
        res["pass_10M"] = res["10M"]["seconds"]["median"] <= 3.0
    return res


def bench_backproject(cfg, tmp: Path) -> dict:
    import numpy as np

    from timelapse_velocity.georeference import backproject
    from timelapse_velocity.render import render

    cam = bench_camera()
    cloud = synthetic_cloud(3_000_000)
    rendering = render(cloud, cam)
    rng = np.random.default_rng(1)
    iy, ix = np.nonzero(rendering.valid)
    k = rng.choice(len(ix), cfg["bp_points"], replace=True)
    px = np.column_stack(
        [ix[k] + rng.uniform(-0.5, 0.5, len(k)), iy[k] + rng.uniform(-0.5, 0.5, len(k))]
    )
    backproject(cam, rendering, px[:1000])  # warm-up (view maps)
    s, out = timed(lambda: backproject(cam, rendering, px), cfg["repeats"])
    rate = [len(px) / t for t in s["values"]]
    return {
        "points": len(px),
        "seconds": s,
        "points_per_s": stats(rate, "points/s"),
        "valid_fraction": round(float(out[0]["valid"].mean()), 3),
        "target_points_per_s": 2e6,
        "pass": statistics.median(rate) >= 2e6,
    }


def _scene_ctx(toml: Path, until: str = "frames"):
    from timelapse_velocity.config import load_project
    from timelapse_velocity.pipeline import Context, run

    project = load_project(toml)
    run(project, until=until)
    return Context(project)


def bench_registration(cfg, tmp: Path, scene: Path | None) -> dict:
    from timelapse_velocity.camera_config import approximate_camera
    from timelapse_velocity.frames import read_image
    from timelapse_velocity.pipeline.artifacts import load_frames, reference_index
    from timelapse_velocity.pipeline.inputs import image_mask, load_pointcloud
    from timelapse_velocity.registration import register_camera

    toml = scene or scene_copy(tmp / "reg_scene")
    ctx = _scene_ctx(toml)
    frames = load_frames(ctx)
    image = read_image(frames.at[reference_index(ctx, frames), "path"])
    mask = image_mask(ctx, image)
    cloud = load_pointcloud(ctx)
    cloud.spacing()
    approx = approximate_camera(ctx.project, image.shape[1], image.shape[0])
    options = ctx.project.registration.options(ctx.project.camera.distortion).replace(
        matcher="sift", iterations=1
    )

    def once():
        return register_camera(image, cloud, approx, options, mask=mask)

    s, out = timed(once, cfg["reg_repeats"])
    r = out[0]
    return {
        "image": f"{image.shape[1]}x{image.shape[0]}",
        "cloud_points": int(len(cloud.xyz)),
        "matcher": "sift",
        "seconds_per_iteration": s,
        "rmse_px": round(float(getattr(r, "rmse_px", float("nan"))), 3),
        "note": "one-iteration register_camera call (render + match + assign + resect)",
    }


def bench_end_to_end(cfg, tmp: Path) -> tuple[dict, Path]:
    toml = scene_copy(tmp / "e2e_scene")
    peak = tmp / "e2e_peak.txt"
    code = (
        "import sys; from pathlib import Path; from timelapse_velocity.cli import main; "
        "rc = main(sys.argv[2:]); "
        "hwm = [l for l in Path('/proc/self/status').read_text().splitlines() "
        "if l.startswith('VmHWM:')]; "
        "Path(sys.argv[1]).write_text(hwm[0].split()[1] if hwm else ''); sys.exit(rc)"
    )
    cmd = [sys.executable, "-c", code, str(peak), "run", str(toml), "-q"]
    la = loadavg()
    r = run_measured(cmd, timeout=cfg["e2e_timeout"])
    txt = peak.read_text().strip() if peak.exists() else ""
    r["maxrss_mb"] = round(int(txt) / 1024, 1) if txt else None
    states = {}
    for f in sorted((toml.parent / "out" / "work" / "state").glob("*.json")):
        states[f.stem] = json.loads(f.read_text()).get("seconds")
    return {
        "scene": "sample_data (21 weekly frames 1024x768, 2000 grid points, sift)",
        "wall_s": r.get("wall_s"),
        "maxrss_mb": r.get("maxrss_mb"),
        "cpu_s": r.get("cpu_s"),
        "rc": r.get("rc"),
        "stage_seconds": states,
        "loadavg": la,
        "runs": 1,
        "stderr_tail": r.get("stderr_tail", "")[-300:] if r.get("rc") else "",
    }, toml


def bench_tracking(cfg, tmp: Path) -> dict:
    script = HERE / "bench_tracking.py"
    if not script.exists():
        return {"skipped": "benchmarks/bench_tracking.py not present"}
    out = tmp / "bench_tracking.json"
    args = [sys.executable, str(script), "--threads", "2", "--out", str(out)] + cfg["tracking_args"]
    la = loadavg()
    data, info = run_child(args, timeout=cfg["child_timeout"])
    if data is None and out.exists():
        data = json.loads(out.read_text())
    return {"args": cfg["tracking_args"], "loadavg": la, "child": info, "result": data}


def bench_paper_run(cfg, tmp: Path) -> dict:
    """benchmarks/bench_paper_run.py in a child (it runs the CLI in a grandchild per run)."""
    script = HERE / "bench_paper_run.py"
    out = tmp / "bench_paper_run.json"
    args = [
        sys.executable,
        str(script),
        "--runs",
        str(cfg["paper_runs"]),
        "--out",
        str(out),
        "--workdir",
        str(tmp / "paper_work"),
    ]
    la = loadavg()
    data, info = run_child(args, timeout=cfg["paper_timeout"])
    if data is None and out.exists():
        data = json.loads(out.read_text())
    shutil.rmtree(tmp / "paper_work", ignore_errors=True)
    res = {"args": args[2:], "loadavg": la, "child": info, "result": data}
    if data is None:
        res["error"] = f"bench_paper_run.py gave no result: {json.dumps(info)[:400]}"
    return res


def bench_scenes(cfg, tmp: Path) -> dict:
    """benchmarks/bench_scenes.py in a child per matcher -> {matcher[_quick]: its result}."""
    script = HERE / "bench_scenes.py"
    res = {"loadavg": loadavg()}
    for matcher in cfg["scenes_matchers"]:
        out = tmp / f"scenes_{matcher}.json"
        args = [
            sys.executable,
            str(script),
            "--matcher",
            matcher,
            "--out",
            str(out),
            "--workdir",
            str(tmp / "scenes_work"),
        ] + cfg["scenes_args"]
        data, info = run_child(args, timeout=cfg["scenes_timeout"])
        if data is None and out.exists():
            data = json.loads(out.read_text())
        shutil.rmtree(tmp / "scenes_work", ignore_errors=True)
        key = matcher + ("_quick" if "--quick" in cfg["scenes_args"] else "")
        res[key] = (
            data
            if data is not None
            else {"error": f"bench_scenes.py gave no result: {json.dumps(info)[:400]}"}
        )
    return res


def bench_pips2(cfg, tmp: Path) -> dict:
    script = HERE / "bench_pips2.py"
    if not script.exists():
        return {"skipped": "benchmarks/bench_pips2.py not present"}
    la = loadavg()
    data, info = run_child(
        [sys.executable, str(script)] + cfg["pips2_args"], timeout=cfg["child_timeout"]
    )
    return {"args": cfg["pips2_args"], "loadavg": la, "child": info, "result": data}


# ---- scaling with sequence length (one fresh process per length)

SEQ_SIZE = (320, 240)


def make_sequence(folder: Path, n: int) -> None:
    """``n`` JPEG frames of a textured scene drifting 0.02 px/frame to the right."""
    import cv2
    import numpy as np

    folder.mkdir(parents=True, exist_ok=True)
    w, h = SEQ_SIZE
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 256, (h + 40, w + 40)).astype(np.uint8), (0, 0), 1.5)
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX)
    for i in range(n):
        M = np.float32([[1, 0, -20 + 0.02 * i], [0, 1, -20]])
        img = cv2.warpAffine(base, M, (w, h), flags=cv2.INTER_LINEAR)
        cv2.imwrite(str(folder / f"f{i:05d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 92])


def scaling_child(folder: str, n: int, points: int, batch: int) -> dict:
    """The track stage's batch loop (TrackBatch + track_batch, streaming) over ``n`` frames."""
    import numpy as np
    import pandas as pd

    from timelapse_velocity.execution import map_batches
    from timelapse_velocity.tracking import batch_ranges, grid_queries
    from timelapse_velocity.tracking_stage import TrackBatch, _tracker, track_batch

    paths = sorted(str(p) for p in Path(folder).glob("*.jpg"))[:n]
    w, h = SEQ_SIZE
    grid = grid_queries(w, h, points)
    _tracker("klt", {})
    rss0 = peak_rss_mb()
    times = pd.Series(pd.date_range("2020-01-01", periods=n, freq="D", tz="UTC"))
    jobs = [
        TrackBatch(
            index=b,
            paths=paths[s0:s1],
            frames=pd.DataFrame(
                {"frame": np.arange(s0, s1, dtype=np.int32), "time": times.iloc[s0:s1].to_numpy()}
            ),
            H=np.repeat(np.eye(3)[None], s1 - s0, axis=0),
            h_ok=np.ones(s1 - s0, bool),
            groups=[("grid", [""] * len(grid), grid)],
            grid_zone=np.full(len(grid), "unassigned", dtype=object),
            stable=np.zeros(len(grid), bool),
        )
        for b, (s0, s1) in enumerate(batch_ranges(n, batch, overlap=1))
    ]
    rows, valid = 0, 0
    t0 = time.perf_counter()
    for j in jobs:  # the stage's loop; each batch's rows reduced at once (streaming)
        part = map_batches(track_batch, [j])[0]
        rows += len(part)
        valid += int(part["valid"].sum())
        bytes_per_row = part.memory_usage(deep=True).sum() / max(len(part), 1)
    wall = time.perf_counter() - t0
    return {
        "frames": n,
        "points": int(len(grid)),
        "batches": len(jobs),
        "wall_s": round(wall, 3),
        "rows": rows,
        "valid_fraction": round(valid / max(rows, 1), 3),
        "tracks_table_mb": round(rows * bytes_per_row / 2**20, 1),
        "rss_after_imports_mb": round(rss0, 1),
        "maxrss_mb": round(peak_rss_mb(), 1),
    }


def bench_scaling(cfg, tmp: Path) -> dict:
    import numpy as np

    lengths = cfg["scaling_lengths"]
    folder = tmp / "sequence"
    t0 = time.perf_counter()
    make_sequence(folder, max(lengths))
    gen_s = time.perf_counter() - t0
    runs = {}
    for n in lengths:
        per = []
        for _ in range(cfg["scaling_repeats"]):
            data, info = run_child(
                [
                    sys.executable,
                    str(Path(__file__).resolve()),
                    "--child-scaling",
                    json.dumps({"folder": str(folder), "n": n, "points": 200, "batch": 11}),
                ],
                timeout=cfg["child_timeout"],
            )
            if data is None:
                return {"error": info}
            data["loadavg"] = loadavg()
            per.append(data)
        runs[str(n)] = {
            "seconds": stats([p["wall_s"] for p in per]),
            "maxrss_mb": stats([p["maxrss_mb"] for p in per], "MiB"),
            "seconds_per_frame": round(statistics.median(p["wall_s"] for p in per) / n, 5),
            "tracks_table_mb": per[0]["tracks_table_mb"],
            "rows": per[0]["rows"],
            "rss_after_imports_mb": per[0]["rss_after_imports_mb"],
            "valid_fraction": per[0]["valid_fraction"],
            "loadavg": per[0]["loadavg"],
            "all_frames_if_held_mb": round(n * SEQ_SIZE[0] * SEQ_SIZE[1] / 2**20, 1),
        }
    ns = np.array(lengths, float)
    ts = np.array([runs[str(n)]["seconds"]["median"] for n in lengths])
    exponent = float(np.polyfit(np.log(ns), np.log(ts), 1)[0]) if len(ns) > 1 else None
    lo, hi = str(min(lengths)), str(max(lengths))
    ratio = runs[hi]["maxrss_mb"]["median"] / runs[lo]["maxrss_mb"]["median"]
    return {
        "sequence": f"{SEQ_SIZE[0]}x{SEQ_SIZE[1]} JPEG, 200 grid points, KLT, batches of 11",
        "generate_s": round(gen_s, 2),
        "lengths": runs,
        "time_exponent": round(exponent, 3) if exponent is not None else None,
        f"maxrss_ratio_{hi}_vs_{lo}": round(ratio, 3),
        "target_ratio": 1.10,
        "pass": ratio <= 1.10,
        "note": "peak RSS (VmHWM) of a fresh process running the track stage's batch loop "
        "with each "
        "batch's rows reduced at once; the tracks table the stage keeps is listed "
        "separately (tracks_table_mb, it grows with frames by design)",
    }


def bench_dask(cfg, tmp: Path, scene: Path | None) -> dict:
    import pandas as pd

    from timelapse_velocity.config import load_project, replace
    from timelapse_velocity.pipeline import run

    toml = scene or scene_copy(tmp / "dask_scene")
    project = load_project(toml)
    if scene is None:
        project = replace(project, "images", end=dt.datetime(2022, 9, 1))
        run(project, until="stabilize")  # registered and stabilised
    project = replace(project, "tracking", batch_frames=6)
    ref = {}

    def track(**kw):
        run(project, stages=["track"], force=True, **kw)
        return pd.read_parquet(project.work_dir / "tracks.parquet")

    out = {"scene": f"sample scene track stage, batches of 6 frames ({toml.parent.name})"}
    s, res = timed(lambda: track(threads=1), cfg["dask_repeats"])
    ref = res[0]
    out["serial"] = {"seconds": s}
    s, res = timed(lambda: track(), cfg["dask_repeats"])
    out["threads_auto"] = {"seconds": s, "identical": bool(res[0].equals(ref))}
    s, res = timed(lambda: track(workers=2), cfg["dask_repeats"])
    out["processes_2"] = {"seconds": s, "identical": bool(res[0].equals(ref))}
    try:
        from distributed import LocalCluster
    except ImportError:
        out["skipped"] = "dask.distributed not installed"
        return out
    for nw in (1, 2):
        with LocalCluster(
            n_workers=nw,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
        ) as cluster:
            addr = cluster.scheduler_address
            track(scheduler=addr)  # warm-up: workers import the package once
            s, res = timed(lambda a=addr: track(scheduler=a), cfg["dask_repeats"])
        out[f"dask_{nw}_workers"] = {"seconds": s, "identical": bool(res[0].equals(ref))}
    t1 = out["dask_1_workers"]["seconds"]["median"]
    t2 = out["dask_2_workers"]["seconds"]["median"]
    out["speedup_2_vs_1_workers"] = round(t1 / t2, 3)
    out["n_batches"] = int(ref["batch"].nunique())
    out["note"] = (
        "stage wall time incl. setup (queries, rendering load); Dask: cluster "
        "start-up and one warm-up run (imports on the workers) excluded; local "
        "processes: pool start-up (spawn + imports) included; 2 CPU cores shared "
        "with other jobs"
    )
    return out


# ----------------------------------------------------------------------------- report


def _fmt_s(s: dict | None) -> str:
    if not s:
        return "n/a"
    if s["runs"] == 1:
        return f"{s['median']:.3g} {s['unit']} (1 run)"
    return f"{s['median']:.3g} {s['unit']} ({s['min']:.3g}..{s['max']:.3g}, {s['runs']} runs)"


def _cpu(s: dict | None) -> str:
    return f"{s['cpu_s_median']:.3g} s" if s and "cpu_s_median" in s else ""


def write_markdown(results: dict, path: Path) -> None:
    m = results["machine"]
    L = [
        "# Benchmark results",
        "",
        f"Measured {results['finished_at']} on {m['cpus']} CPU cores ({m['platform']}, "
        f"Python {m['python']}), mode `{results['mode']}`, {results['total_s']:.0f} s in all.",
        f"Load average at start {m['loadavg_start']}, at end {results['loadavg_end']}.",
        "",
    ]
    merged = results.get("merged", [])
    for mg in merged:
        busy = max(mg["loadavg_start"][0], mg["loadavg_end"][0]) > m["cpus"]
        L += [
            f"Re-measured later and merged (`--only {','.join(mg['sections'])} --merge`): "
            f"{mg['finished_at']}, mode `{mg['mode']}`, {mg['total_s']:.0f} s, load average "
            f"at start {mg['loadavg_start']}, at end {mg['loadavg_end']}"
            + (" (above the core count: shared, or the benchmark's own threads)." if busy else "."),
            "",
        ]
    L += [
        (
            "**The machine was shared with other jobs (load average above the core count), so "
            "every figure is pessimistic.** "
            if max(m["loadavg_start"][0], results["loadavg_end"][0]) > m["cpus"]
            else "The machine was otherwise idle (load average below the core count)"
            + (" during the main run. " if merged else ". ")
        )
        + "Each figure: median of the runs (min..max, runs); the "
        "load average (1/5/15 min) next to it was taken when it was measured.",
        "",
        "Regenerate: `make bench` (full) or `.venv/bin/python benchmarks/run_benchmarks.py "
        "--quick`. *cpu* is this process's CPU time (all its threads) for the "
        "median run; wall time well above cpu/cores means the process waited for the CPU.",
        "",
        "| figure | value (wall) | cpu | target | load |",
        "|---|---|---|---|---|",
    ]

    def row(name, value, target="", load="", cpu=""):
        L.append(f"| {name} | {value} | {cpu} | {target} | {load} |")

    r = results["sections"]
    if "scan" in r and "seconds" in r["scan"]:
        s = r["scan"]
        row(
            f"scan {s['files']:,} files (names -> times, weekly schedule)",
            _fmt_s(s["seconds"]),
            f"<= 10 s: {'pass' if s['pass'] else 'FAIL'}",
            s["seconds"]["loadavg"],
            _cpu(s["seconds"]),
        )
    if "render" in r:
        for k, v in r["render"].items():
            if isinstance(v, dict) and "seconds" in v:
                tgt = (
                    f"<= 3 s: {'pass' if r['render'].get('pass_10M') else 'FAIL'}"
                    if k == "10M"
                    else ""
                )
                row(
                    f"render {k} points at 2048x1536",
                    _fmt_s(v["seconds"]),
                    tgt,
                    v["seconds"]["loadavg"],
                    _cpu(v["seconds"]),
                )
    if "backproject" in r and "points_per_s" in r["backproject"]:
        b = r["backproject"]
        p = b["points_per_s"]
        row(
            f"back-projection ({b['points']:,} px)",
            f"{p['median'] / 1e6:.2f} M points/s ({p['min'] / 1e6:.2f}..{p['max'] / 1e6:.2f})",
            f">= 2 M/s: {'pass' if b['pass'] else 'FAIL'}",
            b["seconds"]["loadavg"],
            _cpu(b["seconds"]),
        )
    tk = (r.get("tracking") or {}).get("result") or {}
    if "track_2000x19" in tk:
        b = tk["track_2000x19"]
        row(
            f"KLT, {tk['points']} points x {tk['frames']} frames of {tk['size']} ({tk['source']}, "
            f"decoded; cv2 threads {tk['threads']})",
            f"{b['wall_s']:.2f} s (best of runs); valid {b['valid_fraction']:.3f}",
            f"<= 3 s: {'pass' if b['wall_s'] <= 3 else '**FAIL**'}",
            b["loadavg"],
            f"{b['cpu_s']} s",
        )
    if "decode_floor_400" in tk:
        f = tk["decode_floor_400"]
        row(
            f"decode floor: {f['frames']} JPEGs {tk['size']} to grey, one thread "
            "(before and after each run)",
            f"{f['wall_s']:.2f} s (median of {f['runs']}: {f['all_wall_s']})",
            "",
            f["loadavg"],
            f"{f['cpu_s']} s",
        )
        for k in [k for k in tk if k.startswith("track_400_")]:
            v = tk[k]
            how = k[10:].replace("_", " ") + (
                ", the pipeline's default" if v.get("pipeline_default") else ""
            )
            row(
                f"{f['frames']}-frame tracking run, {how} ({v['batches']} "
                f"batches, decode + track + rows)",
                f"{v['wall_s']:.1f} s = "
                f"{v['ratio_to_floor']}x its floor (median; {v.get('all_ratios', '')})",
                f"<= 2x: {'pass' if v['ratio_to_floor'] <= 2 else '**FAIL**'}",
                v["loadavg"],
                f"{v['cpu_s']} s" if not v.get("cpu_note") else "",
            )
    if "registration" in r and "seconds_per_iteration" in r["registration"]:
        g = r["registration"]
        row(
            f"registration, one sift iteration ({g['image']}, {g['cloud_points']:,} pts)",
            _fmt_s(g["seconds_per_iteration"]),
            "",
            g["seconds_per_iteration"]["loadavg"],
            _cpu(g["seconds_per_iteration"]),
        )
    if "end_to_end" in r and r["end_to_end"].get("wall_s") is not None:
        e = r["end_to_end"]
        row(
            "end to end, sample scene (wall)",
            f"{e['wall_s']:.1f} s (1 run, rc {e['rc']})",
            "",
            e["loadavg"],
            f"{e['cpu_s']} s",
        )
        row("end to end, sample scene (peak RSS, VmHWM)", f"{e['maxrss_mb']} MiB", "", e["loadavg"])
    pr = (r.get("paper_run") or {}).get("result") or {}
    if pr.get("wall_s"):
        sc = pr["scene"]
        what = (
            f"{sc['frames']} frames {sc['width']}x{sc['height']}, {sc['grid_points']} points, "
            f"{sc['cloud_points']:,} cloud points"
        )
        ok_t = "pass" if pr["pass_time"] else "**FAIL**"
        ok_a = "pass" if pr["pass_accuracy"] else "**FAIL**"
        row(
            f"paper-sized run, end to end ({what}; wall)",
            _fmt_s(pr["wall_s"]),
            f"<= {pr['target_wall_s']:.0f} s: {ok_t}",
            pr["loadavg"],
            f"{pr['cpu_s']['median']:.3g} s",
        )
        rss = pr["peak_rss_mb"]
        row(
            "paper-sized run (peak RSS, VmHWM of the child)",
            f"{rss['median']:.0f} MiB"
            + (
                f" ({rss['min']:.0f}..{rss['max']:.0f}, {rss['runs']} runs)"
                if rss["runs"] > 1
                else " (1 run)"
            ),
            "",
            pr["loadavg"],
        )
        st = pr["stage_seconds"]
        order = (
            "frames",
            "stabilize",
            "register",
            "track",
            "georeference",
            "kinematics",
            "validate",
            "export",
        )
        row(
            "paper-sized run, seconds per stage (median; min..max)",
            ", ".join(
                f"{k} {st[k]['median']:.3g}"
                + (f" ({st[k]['min']:.3g}..{st[k]['max']:.3g})" if st[k]["runs"] > 1 else "")
                for k in sorted(st, key=lambda k: order.index(k) if k in order else 99)
            ),
            "",
            "",
        )
        row(
            "paper-sized run, track stage share",
            f"{st.get('track', {}).get('median', 0):.3g} s = {100 * pr['track_share']:.1f} % of "
            f"the wall; everything else {pr['wall_outside_track_s']:.3g} s",
            "",
            "",
        )
        a = pr.get("accuracy") or {}
        if a:
            row(
                "paper-sized run, accuracy vs truth",
                f"registration RMSE {a['rmse_px']:.3g} px, rotation error "
                f"{a['rotation_error_deg']:.3g} deg, centre error {a['centre_error_m']:.3g} m; "
                f"moving-zone median v3d {a['median_moving_m_per_day']:.4f} m/day vs truth "
                f"{a['true_median_moving_m_per_day']:.4f} ({a['median_error_pct']:+.2f} %), "
                f"LoD {a['lod_m_per_day']:.4f} m/day; {len(a.get('iterations') or [])} "
                "registration iterations run",
                f"RMSE <= {a['limits']['rmse_px']:g} px, error within +-"
                f"{a['limits']['abs_median_error_pct']:g} %: {ok_a}",
                "",
            )
    elif "paper_run" in r:
        row("paper-sized run, end to end", "failed (see Errors)", "<= 120 s: **FAIL**", "")
    if "scaling" in r and "lengths" in r["scaling"]:
        sc = r["scaling"]
        for n, v in sc["lengths"].items():
            row(
                f"track loop {n} frames ({sc['sequence']})",
                f"{_fmt_s(v['seconds'])}; peak RSS {v['maxrss_mb']['median']:.0f} MiB",
                "",
                v["loadavg"],
            )
        key = [k for k in sc if k.startswith("maxrss_ratio")][0]
        row("time exponent (t ~ frames^k)", f"{sc['time_exponent']}", "~1 (linear)", "")
        row(
            f"peak RSS ratio ({key[13:].replace('_', ' ')})",
            f"{sc[key]}",
            f"<= 1.10: {'pass' if sc['pass'] else 'FAIL'}",
            "",
        )
    if "dask" in r and "serial" in r["dask"]:
        d = r["dask"]
        for k in ("serial", "threads_auto", "processes_2", "dask_1_workers", "dask_2_workers"):
            if k in d:
                same = "" if k == "serial" else f", identical: {d[k]['identical']}"
                row(
                    f"track stage, {k.replace('_', ' ')}",
                    _fmt_s(d[k]["seconds"]) + same,
                    "",
                    d[k]["seconds"]["loadavg"],
                    _cpu(d[k]["seconds"]),
                )
        if "speedup_2_vs_1_workers" in d:
            row(
                "Dask speed-up 2 vs 1 workers",
                f"{d['speedup_2_vs_1_workers']}x ({d['n_batches']} batches)",
                "",
                "",
            )
    sc = r.get("scenes") or {}
    runs = {k: v for k, v in sc.items() if isinstance(v, dict) and "scenes" in v}
    if runs:
        from bench_scenes import markdown_table

        L += [
            "",
            "## scenes (benchmarks/bench_scenes.py: the synthetic scene family, default "
            "config, end to end)",
            "",
            "Per scene: completed (else the stage it stopped in and its error), the "
            "registered camera's errors against the truth (rotation, centre, focal length), "
            "truth ground points reprojected by it (median / p90 px over the visible "
            "ground; target <= 0.5 / 1.5 px), the registration's held-out error when "
            "camera.json reports it, register seconds, the moving zone's median abs speed "
            "error per interval (and % of the true median), the share of velocities within "
            "max(0.02 m/day, 20 %), the share of intervals whose median speed is within "
            "that (target >= 80 %), the median direction error, the stable zone's LoD and "
            "p95 speed, and that p95 over the median theoretical speed sigma of the stable "
            "velocities (pooled) and the p95 of each stable speed over its own sigma (per "
            "velocity; target <= 2; sigma includes the tracking precision since "
            "2026-12-21, the registration RMSE alone before). Ground points are those the "
            "true lens model images (corners beyond a strong barrel distortion's fold are "
            "left out).",
        ]
        for k in sorted(runs):
            L += [""] + markdown_table(runs[k])
    for name in ("tracking", "pips2"):
        v = r.get(name)
        if v is None:
            continue
        L += ["", f"## {name} (merged from benchmarks/bench_{name}.py)", ""]
        if "skipped" in v:
            L.append(v["skipped"])
        elif v.get("result") is None:
            L.append(f"failed: {json.dumps(v.get('child'))[:400]}")
        else:
            L += [
                "```json",
                json.dumps(v["result"], indent=1)[:6000],
                "```",
                f"args {v['args']}, load at start {v['loadavg']}",
            ]
    if pr.get("wall_s"):
        sc = pr["scene"]
        L += [
            "",
            "*paper_run*: benchmarks/bench_paper_run.py; the real command line "
            "(`timelapse-velocity run project.toml -q`) in a child process on a fresh copy of "
            f"the cached synthetic scene ({sc['frames']} weekly JPEGs {sc['width']}x"
            f"{sc['height']}, UAV cloud {sc['cloud_points']:,} points at "
            f"{sc['uav_spacing_m']:.4f} m spacing, grid_points {sc['grid_points']}, "
            f"batch_frames {sc['batch_frames']} -> batches {pr.get('batches')}, "
            f"{sc['matcher']} registration with {sc['iterations']} iterations); scene "
            "generation (once, cached) not timed. Wall and CPU (user + system) of that "
            "child, peak RSS its VmHWM; stage seconds from `out/work/state/*.json`; "
            f"{pr['startup_and_overhead_s']:.2g} s of the wall is start-up (imports) and "
            f"bookkeeping outside the stages. Environment: {pr.get('env')}."
            + (
                ""
                if pr.get("same_code_all_runs", True)
                else " **The package's sources changed between or during these runs**: the "
                "spread includes code changes."
            ),
        ]
    for name in ("end_to_end", "scaling", "dask", "render", "registration"):
        note = r.get(name, {}).get("note") if isinstance(r.get(name), dict) else None
        if note:
            L.append(f"\n*{name}*: {note}")
    if "end_to_end" in r and r["end_to_end"].get("stage_seconds"):
        L += [
            "",
            "End-to-end stage seconds: "
            + ", ".join(f"{k} {v}" for k, v in r["end_to_end"]["stage_seconds"].items()),
        ]
    errs = {k: v["error"] for k, v in r.items() if isinstance(v, dict) and "error" in v}
    if errs:
        L += ["", "## Errors", "", "```", json.dumps(errs, indent=1)[:3000], "```"]
    path.write_text("\n".join(L) + "\n")


# ----------------------------------------------------------------------------- main


def config(quick: bool) -> dict:
    if quick:
        return {
            "repeats": 1,
            "reg_repeats": 1,
            "render_millions": [1, 10],
            "bp_points": 1_000_000,
            "scaling_lengths": [100, 400],
            "scaling_repeats": 1,
            "dask_repeats": 1,
            "e2e_timeout": 400,
            "child_timeout": 300,
            "paper_runs": 1,
            "paper_timeout": 1500,
            "tracking_args": "--runs 1 --repeat 1 --no-stabilize --run-repeats 1".split(),
            "pips2_args": "--sizes 1024x768 --S 8 --N 256 --iters 1 --enc-frames 2 "
            "--threads 2".split(),
            "scenes_matchers": ["sift"],
            "scenes_args": ["--quick", "--timeout", "600"],
            "scenes_timeout": 7200,
        }
    return {
        "repeats": 3,
        "reg_repeats": 2,
        "render_millions": [1, 10, 30],
        "bp_points": 2_000_000,
        "scaling_lengths": [100, 400, 1600],
        "scaling_repeats": 1,
        "dask_repeats": 2,
        "e2e_timeout": 600,
        "child_timeout": 600,
        "paper_runs": 3,
        "paper_timeout": 2400,
        "tracking_args": ["--runs", "2", "--repeat", "1"],
        "pips2_args": "--sizes 1024x768 --S 8 --N 512 --iters 2 --enc-frames 2 --threads 2".split(),
        "scenes_matchers": ["lightglue", "sift", "xfeat"],
        "scenes_args": ["--timeout", "1200"],
        "scenes_timeout": 6 * 3600,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats and sizes (~3 min)")
    ap.add_argument("--only", help=f"comma-separated sections of {','.join(SECTIONS)}")
    ap.add_argument("--out-dir", type=Path, default=HERE, help="where results.json/RESULTS.md go")
    ap.add_argument(
        "--merge",
        action="store_true",
        help="keep the other sections of the existing results.json (with --only)",
    )
    ap.add_argument("--child-scaling", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child_scaling:
        c = json.loads(a.child_scaling)
        print(json.dumps(scaling_child(c["folder"], c["n"], c["points"], c["batch"])))
        return 0
    todo = a.only.split(",") if a.only else [s for s in SECTIONS if s not in ON_REQUEST]
    bad = [s for s in todo if s not in SECTIONS]
    if bad:
        ap.error(f"unknown section(s) {bad}; expected some of {', '.join(SECTIONS)}")
    cfg = config(a.quick)
    results = {
        "mode": "quick" if a.quick else "full",
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "loadavg_start": loadavg(),
        },
        "config": cfg,
        "sections": {},
    }
    t_all = time.perf_counter()
    scene = None
    with tempfile.TemporaryDirectory(prefix="tlv_bench_") as td:
        tmp = Path(td)
        for name in SECTIONS:
            if name not in todo:
                continue
            print(f"[bench] {name} ... (load {loadavg()})", file=sys.stderr, flush=True)
            t0 = time.perf_counter()
            try:
                if name == "end_to_end":
                    res, toml = bench_end_to_end(cfg, tmp)
                    scene = toml if res.get("rc") == 0 else None
                elif name in ("registration", "dask"):
                    res = globals()[f"bench_{name}"](cfg, tmp, scene)
                else:
                    res = globals()[f"bench_{name}"](cfg, tmp)
            except Exception as exc:  # a failed section is reported, the others still run
                res = {"error": f"{type(exc).__name__}: {exc}"}
            res["section_s"] = round(time.perf_counter() - t0, 1)
            res["measured_at"] = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
            results["sections"][name] = res
            print(f"[bench] {name} done in {res['section_s']} s", file=sys.stderr, flush=True)
    results["total_s"] = round(time.perf_counter() - t_all, 1)
    results["loadavg_end"] = loadavg()
    results["finished_at"] = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    prev_path = a.out_dir / "results.json"
    if a.merge and prev_path.exists():
        prev = json.loads(prev_path.read_text())
        run = {k: results[k] for k in ("mode", "total_s", "loadavg_end", "finished_at")}
        run.update(sections=todo, loadavg_start=results["machine"]["loadavg_start"])
        prev["sections"] = {**prev.get("sections", {}), **results["sections"]}
        prev.setdefault("config", {}).update(
            {k: v for k, v in cfg.items() if k not in prev["config"]}
        )
        prev["merged"] = [m for m in prev.get("merged", []) if set(m["sections"]) - set(todo)] + [
            run
        ]
        results = prev
    a.out_dir.mkdir(parents=True, exist_ok=True)
    (a.out_dir / "results.json").write_text(json.dumps(results, indent=1, default=str) + "\n")
    write_markdown(results, a.out_dir / "RESULTS.md")
    print(
        f"wrote {a.out_dir / 'results.json'} and {a.out_dir / 'RESULTS.md'} "
        f"({time.perf_counter() - t_all:.0f} s)",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
