"""Scene-family benchmark (issue #16): >= 10 synthetic scenes of other cameras, ranges, views,
terrain, light and timing (``timelapse_velocity.sample.family``) run end to end with the
default config, each through the real command line (``timelapse-velocity run project.toml
-q``) in a child process with a timeout; a failed run is recorded, not fatal. Per scene:
completed (rc, the stage it stopped in, the error's last line), camera errors against the
truth, truth ground points reprojected by the registered camera (median / p90 px), the
registration's held-out error when camera.json reports it, register seconds, moving-zone
velocity errors, stable LoD and p95 (``timelapse_velocity.sample.metrics``).

Scenes are generated once (untimed, in a child each) and cached under
``${TLV_BENCH_CACHE:-~/.cache/timelapse-velocity/bench}/scenes/<name>_<key>``; the key hashes
the spec and the generator's source.

    .venv/bin/python benchmarks/bench_scenes.py                      # 10 scenes, LightGlue
    .venv/bin/python benchmarks/bench_scenes.py --matcher sift --quick
    .venv/bin/python benchmarks/bench_scenes.py --matcher sift --merge  # into results.json
    .venv/bin/python benchmarks/bench_scenes.py --no-dst              # no DST-crossing survey

``--quick``: scenes scaled to 640 px wide, 5 weekly frames, 0.5 M cloud points. JSON on
stdout and in ``--out`` (default benchmarks/scenes.json); ``--merge`` also puts it into
benchmarks/results.json (section ``scenes``, keyed by matcher) and rewrites RESULTS.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from childproc import run_timed  # noqa: E402

#: the family seed of the benchmark (not used while writing the generator)
FAMILY_SEED = 2026
GENERATOR_SOURCES = (
    "sample/scene.py",
    "sample/outputs.py",
    "sample/render.py",
    "sample/terrain.py",
    "sample/family.py",
    "camera.py",
)
#: acceptance of issue #16 for the ground reprojection (px)
TARGET_MEDIAN_PX, TARGET_P90_PX = 0.5, 1.5


def log(msg: str) -> None:
    print(
        f"[scenes] {msg} (load {[round(x, 2) for x in os.getloadavg()]})",
        file=sys.stderr,
        flush=True,
    )


def cache_root() -> Path:
    env = os.environ.get("TLV_BENCH_CACHE")
    base = (
        Path(env).expanduser() if env else Path.home() / ".cache" / "timelapse-velocity" / "bench"
    )
    return base / "scenes"


def spec_key(spec_dict: dict) -> str:
    import timelapse_velocity

    pkg = Path(timelapse_velocity.__file__).resolve().parent
    h = hashlib.sha256(json.dumps(spec_dict, sort_keys=True).encode())
    for name in GENERATOR_SOURCES:
        h.update(name.encode() + b"\0" + (pkg / name).read_bytes())
    return h.hexdigest()[:12]


def specs(n: int, seed: int, quick: bool, dst: bool, presets: list[str]) -> list:
    from timelapse_velocity.sample.family import family, preset, scaled

    out = [preset(p) for p in presets] + family(n, seed, dst=dst)
    if not dst:
        from dataclasses import replace

        out = [replace(s, dst_crossing=False) for s in out]
    if quick:
        out = [scaled(s, 640, n_frames=5, uav_points=500_000) for s in out]
    return out


def ensure_scene(spec, root: Path, timeout: float) -> tuple[Path | None, dict]:
    """The cached scene folder of ``spec`` (generated in a child when missing)."""
    d = spec.to_dict()
    folder = root / f"{spec.name}_{spec_key(d)}"
    if (folder / "truth" / "spec.json").is_file() and (folder / "project.toml").is_file():
        return folder, {"generated": False}
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=folder.name + ".tmp-", dir=root))
    cmd = [
        sys.executable,
        "-m",
        "timelapse_velocity.sample.family",
        str(tmp),
        "--spec-json",
        json.dumps(d),
    ]
    r = run_timed(cmd, timeout, ROOT)
    if r["rc"] != 0:
        shutil.rmtree(tmp, ignore_errors=True)
        return None, {
            "generated": False,
            "generate_error": f"rc {r['rc']}: {last_error(r['stderr_tail'])}",
        }
    if folder.exists():
        shutil.rmtree(folder)
    os.chmod(tmp, 0o755)
    os.replace(tmp, folder)
    return folder, {"generated": True, "generate_s": r["wall_s"]}


def set_matcher(toml: Path, matcher: str | None) -> None:
    """Put ``matcher = ...`` into the copy's [registration] (None: the default)."""
    if matcher:
        text = re.sub(r'(?m)^matcher = "[^"]*"\n', "", toml.read_text())
        toml.write_text(
            text.replace("[registration]\n", f'[registration]\nmatcher = "{matcher}"\n', 1)
        )


def last_error(tail: str) -> str:
    lines = [ln for ln in tail.strip().splitlines() if ln.strip()]
    errs = [ln for ln in lines if ln.lower().startswith("error") or "Error" in ln]
    return (errs[-1] if errs else (lines[-1] if lines else ""))[:400]


def run_scene(spec, folder: Path, work: Path, matcher: str | None, timeout: float) -> dict:
    from timelapse_velocity.pipeline import STAGES
    from timelapse_velocity.sample.metrics import scene_truth_metrics

    dest = work / spec.name
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(folder, dest, ignore=shutil.ignore_patterns("out"))
    toml = dest / "project.toml"
    set_matcher(toml, matcher)
    cmd = [sys.executable, "-m", "timelapse_velocity", "run", str(toml), "-q"]
    r = run_timed(cmd, timeout, ROOT)
    out = dest / "out"
    stages = {}
    for f in sorted((out / "work" / "state").glob("*.json")):
        stages[f.stem] = json.loads(f.read_text()).get("seconds")
    done = [s for s in STAGES if s in stages]
    failed_in = None if r["rc"] == 0 else next((s for s in STAGES if s not in stages), "?")
    res = {
        "rc": r["rc"],
        "completed": r["rc"] == 0,
        "wall_s": r["wall_s"],
        "stages_done": done,
        "failed_in": failed_in,
        "error": "" if r["rc"] == 0 else last_error(r["stderr_tail"]),
        "register_s": stages.get("register"),
        "stage_seconds": stages,
    }
    try:
        res["metrics"] = scene_truth_metrics(dest, out)
    except Exception as exc:  # noqa: BLE001  (a metric failure is recorded too)
        res["metrics_error"] = f"{type(exc).__name__}: {exc}"
    return res


def scene_summary(spec, folder: Path | None) -> dict:
    info = {
        "name": spec.name,
        "seed": spec.seed,
        "size": f"{spec.width}x{spec.height}",
        "focal_px": spec.focal_px,
        "range_m": spec.range_m,
        "view": spec.view,
        "texture": spec.texture,
        "dst_crossing": spec.dst_crossing,
        "frames": spec.n_frames + spec.off_schedule_frames,
        "cloud_age_days": spec.cloud_age_days,
    }
    if folder is not None:
        cam = json.loads((folder / "truth" / "spec.json").read_text())["camera"]
        sc = json.loads((folder / "truth" / "scene.json").read_text())
        info.update(
            range_true_m=round(cam["range_m"], 1),
            los_elevation_deg=round(cam["los_elevation_deg"], 2),
            true_median_m_per_day=round(sc["true_median_velocity_m_per_day"], 4),
            moving_pixel_fraction=round(sc["moving_pixel_fraction"], 3),
        )
    return info


def run(a) -> dict:
    root = a.cache or cache_root()
    todo = specs(a.n, a.seed, a.quick, not a.no_dst, a.presets)
    if a.only:
        todo = [s for s in todo if s.name in a.only.split(",")]
    result = {
        "matcher": a.matcher or "lightglue (the default)",
        "quick": a.quick,
        "family_seed": a.seed,
        "n": len(todo),
        "timeout_s": a.timeout,
        "started_at": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "loadavg_start": [round(x, 2) for x in os.getloadavg()],
        "scenes": [],
    }
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="tlv_scenes_") as td:
        work = a.workdir or Path(td)
        work.mkdir(parents=True, exist_ok=True)
        for spec in todo:
            if a.budget and time.perf_counter() - t0 > a.budget:
                result["scenes"].append({**scene_summary(spec, None), "skipped": "time budget"})
                continue
            log(f"{spec.name}: generate")
            folder, gen = ensure_scene(spec, root, a.gen_timeout)
            row = {**scene_summary(spec, folder), **gen}
            if folder is not None and not a.generate_only:
                log(f"{spec.name}: run ({result['matcher']})")
                row.update(run_scene(spec, folder, work, a.matcher, a.timeout))
                m = row.get("metrics", {})
                log(
                    f"{spec.name}: rc {row['rc']} in {row['wall_s']:.0f} s"
                    f"{' (' + row['error'] + ')' if row['error'] else ''}; ground reprojection "
                    f"{m.get('ground_reproj_median_px', float('nan')):.3g} / "
                    f"{m.get('ground_reproj_p90_px', float('nan')):.3g} px"
                )
            result["scenes"].append(row)
            if a.out:  # partial results survive a killed benchmark
                a.out.write_text(json.dumps(result, indent=1, default=str) + "\n")
    result["total_s"] = round(time.perf_counter() - t0, 1)
    result["finished_at"] = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    result["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
    result["summary"] = summarise(result)
    return result


def summarise(result: dict) -> dict:
    """Counts of a result: completed, ran, registered, within the reprojection target."""
    ran = [s for s in result["scenes"] if "rc" in s]
    ok = [s for s in ran if s.get("metrics", {}).get("ground_reproj_p90_px") is not None]
    return {
        "completed": sum(1 for s in ran if s["completed"]),
        "ran": len(ran),
        "registered": len(ok),
        "within_reprojection_target": sum(
            1
            for s in ok
            if s["metrics"]["ground_reproj_median_px"] <= TARGET_MEDIAN_PX
            and s["metrics"]["ground_reproj_p90_px"] <= TARGET_P90_PX
        ),
        "target": f"ground reprojection median <= {TARGET_MEDIAN_PX} px, p90 <= {TARGET_P90_PX} px",
    }


def _f(v, fmt="{:.3g}") -> str:
    return "" if v is None else (fmt.format(v) if isinstance(v, (int, float)) else str(v))


def markdown_table(res: dict) -> list[str]:
    """Markdown lines: one table row per scene of one bench_scenes result."""
    s = res.get("summary", {})
    L = [
        f"Matcher {res['matcher']}{' (quick scenes)' if res.get('quick') else ''}, family seed "
        f"{res['family_seed']}, {res['n']} scenes, measured {res.get('finished_at')} (load "
        f"{res.get('loadavg_start')} .. {res.get('loadavg_end')}), {res.get('total_s')} s: "
        f"**{s.get('completed')} of {s.get('ran')} completed**, {s.get('registered')} "
        f"registered, {s.get('within_reprojection_target')} within the target "
        f"({s.get('target')}).",
        "",
        "| scene | size, f px, range m, view | completed | rot deg | centre m | f % | ground "
        "reproj med / p90 px | held-out med / p95 px | register s | moving MAE m/d (% of true) | "
        "within | intervals within | dir deg | stable LoD / p95 m/d | stable p95 / sigma_v "
        "(pooled; per velocity) |",
        "|" + "---|" * 15,
    ]
    for r in res["scenes"]:
        m = r.get("metrics", {})
        q = m.get("quality", {})
        held = q.get("heldout_px", q.get("heldout_median_px"))
        if isinstance(held, dict):  # {median, p95}
            held = " / ".join(_f(held.get(k)) for k in ("median", "p95") if k in held)
        if "skipped" in r:
            done = f"skipped ({r['skipped']})"
        elif "rc" not in r:
            done = "no scene: " + r.get("generate_error", "")
        else:
            done = (
                "yes"
                if r["completed"]
                else (f"**no** ({r['failed_in']}: {r['error'][:160].replace('|', '/')})")
            )
        what = (
            f"{r['size']}, {r['focal_px']:.0f}, {r.get('range_true_m', r['range_m']):.0f}, "
            f"{r['view']}{', DST' if r['dst_crossing'] else ''}"
        )
        mae = m.get("moving_median_abs_error_m_per_day")
        L.append(
            "| "
            + " | ".join(
                [
                    r["name"],
                    what,
                    done,
                    _f(m.get("rotation_error_deg")),
                    _f(m.get("centre_error_m")),
                    _f(m.get("focal_error_pct"), "{:+.2f}"),
                    (
                        f"{m['ground_reproj_median_px']:.3g} / {m['ground_reproj_p90_px']:.3g}"
                        if "ground_reproj_median_px" in m
                        else (
                            f"(approx. camera {m['approx']['ground_reproj_median_px']:.3g})"
                            if "approx" in m
                            else ""
                        )
                    ),
                    _f(held),
                    _f(r.get("register_s"), "{:.0f}"),
                    (
                        f"{mae:.3f} ({m['moving_median_abs_error_pct']:.0f} %)"
                        if mae is not None
                        else ""
                    ),
                    _f(m.get("moving_within_share"), "{:.0%}"),
                    _f(m.get("intervals_within_share"), "{:.0%}"),
                    _f(m.get("direction_error_median_deg"), "{:.1f}"),
                    (
                        f"{_f(m.get('lod_m_per_day'))} / {_f(m.get('stable_p95_m_per_day'))}"
                        if "stable_velocities" in m
                        else ""
                    ),
                    "; ".join(
                        _f(m.get(k), "{:.2f}")
                        for k in ("stable_p95_over_sigma_v", "stable_p95_of_v_over_sigma_v")
                        if k in m
                    ),
                ]
            )
            + " |"
        )
    return L


def merge_into_results(res: dict, results_path: Path) -> None:
    """Put ``res`` into results.json (section ``scenes``, keyed by matcher; the run listed
    under ``merged``) and rewrite RESULTS.md (run_benchmarks.write_markdown)."""
    import run_benchmarks as rb

    if "finished_at" not in res:  # the partial result of a killed benchmark
        res.update(
            finished_at=f"{res['started_at']} (partial: {len(res['scenes'])} scenes)",
            total_s=None,
            loadavg_end=None,
            summary=summarise(res),
        )
    results = json.loads(results_path.read_text())
    sec = results.setdefault("sections", {}).setdefault("scenes", {})
    key = (res["matcher"].split()[0]) + ("_quick" if res["quick"] else "")
    sec[key] = res
    sec["measured_at"] = res["finished_at"]
    results["merged"] = [m for m in results.get("merged", []) if m.get("scenes_key") != key]
    results["merged"].append(
        {
            "mode": "quick" if res["quick"] else "full",
            "total_s": res["total_s"],
            "loadavg_start": res["loadavg_start"],
            "loadavg_end": res["loadavg_end"],
            "finished_at": res["finished_at"],
            "sections": ["scenes"],
            "scenes_key": key,
        }
    )
    results_path.write_text(json.dumps(results, indent=1, default=str) + "\n")
    rb.write_markdown(results, results_path.parent / "RESULTS.md")


def main(argv=None) -> int:
    from timelapse_velocity.matching import METHODS

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=10, help="family scenes (default 10)")
    ap.add_argument("--seed", type=int, default=FAMILY_SEED, help="family seed")
    ap.add_argument("--presets", default="", help="comma-separated presets to add")
    ap.add_argument("--only", help="comma-separated scene names to run")
    ap.add_argument(
        "--matcher", choices=METHODS, help="registration matcher (default: the config's default)"
    )
    ap.add_argument("--quick", action="store_true", help="small scenes (640 px, 5 frames)")
    ap.add_argument(
        "--no-dst", action="store_true", help="no scene crosses the end of daylight saving time"
    )
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per run")
    ap.add_argument("--gen-timeout", type=float, default=900.0, help="seconds per generation")
    ap.add_argument(
        "--budget",
        type=float,
        default=None,
        help="stop starting new scenes after this many seconds (rest: skipped)",
    )
    ap.add_argument("--cache", type=Path, help="scene cache (default $TLV_BENCH_CACHE/scenes)")
    ap.add_argument("--workdir", type=Path, help="where runs happen (default: temporary)")
    ap.add_argument("--generate-only", action="store_true", help="only build the cache")
    ap.add_argument(
        "--out", type=Path, help="JSON result (default benchmarks/scenes_<matcher>[_quick].json)"
    )
    ap.add_argument(
        "--merge",
        action="store_true",
        help="also merge into benchmarks/results.json and rewrite RESULTS.md",
    )
    a = ap.parse_args(argv)
    a.presets = [p for p in a.presets.split(",") if p]
    if not a.generate_only:
        a.out = a.out or HERE / f"scenes_{a.matcher or 'default'}{'_quick' if a.quick else ''}.json"
        a.out.parent.mkdir(parents=True, exist_ok=True)
    else:
        a.out = None
    res = run(a)
    text = json.dumps(res, indent=1, default=str)
    if a.out:
        a.out.write_text(text + "\n")
        if a.merge:
            merge_into_results(res, HERE / "results.json")
    print(text)
    print("\n".join(markdown_table(res)), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
