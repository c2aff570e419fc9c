"""Near-ground matches (``[registration] near_ground_scale``) on scenes with a near foreground.

Scenes: the family scene s2026-00 at 1024 px (flat view, f 1459 px, matches 650-1100 m
away, ground down to ~30 m) and four variants of its camera type that were not tuned on
(new terrain / texture seeds 9200-9203, line of sight 13-19 deg, yaw -8..12 deg, range
650-1000 m); 4-5 frames, a 1M-point cloud. Each is registered (the register stage only,
default config but the matcher) with ``near_ground_scale = 0`` and, where that camera
leaves more than 10 % of the visible ground nearer than half its nearest matches (the
near-ground warning), with the default (2). Reported per scene: the truth ground points'
reprojection median / p90 (px), the near share, the near-ground matches per iteration, the
warnings and the seconds.

    .venv/bin/python benchmarks/bench_near_ground.py --matcher sift \
        --out benchmarks/near_ground_sift.json

Scenes are cached under ``$TLV_BENCH_CACHE/scenes/near_ground`` (default
``~/.cache/timelapse-velocity/bench``); the runs go to a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_scenes import cache_root  # noqa: E402

#: (line of sight deg, yaw offset deg, range m) of the variants v0..v3
VARIANTS = ((13.0, -8.0, 650.0), (15.0, 6.0, 900.0), (17.0, 0.0, 750.0), (19.0, 12.0, 1000.0))
WIDTH = 1024


def scene_specs() -> list:
    """The scaled s2026-00 and its four variants (SceneSpec, at WIDTH px)."""
    from timelapse_velocity.sample.family import TEXTURES, family, scaled

    base = family(10, 2026)[0]
    specs = [scaled(base, WIDTH, n_frames=5, uav_points=1_000_000)]
    for k, (los, yaw, rng) in enumerate(VARIANTS):
        v = replace(
            base,
            name=f"v{k}",
            seed=9200 + k,
            los_elevation_deg=los,
            texture=TEXTURES[k % 3],
            yaw_offset_deg=yaw,
            range_m=rng,
        )
        specs.append(scaled(v, WIDTH, n_frames=4, uav_points=1_000_000))
    return specs


def register(scene: Path, work: Path, matcher: str, scale: int) -> dict:
    """Register a copy of ``scene`` with ``near_ground_scale = scale`` -> its row."""
    from timelapse_velocity.camera import Camera
    from timelapse_velocity.config import load_project
    from timelapse_velocity.pipeline import run
    from timelapse_velocity.sample.metrics import ground_reprojection

    d = work / f"{scene.name}_{matcher}_ng{scale}"
    shutil.rmtree(d, ignore_errors=True)
    shutil.copytree(scene, d, ignore=shutil.ignore_patterns("out"))
    toml = d / "project.toml"
    toml.write_text(
        toml.read_text().replace(
            "[registration]\n",
            f'[registration]\nmatcher = "{matcher}"\nnear_ground_scale = {scale}\n',
        )
    )
    project = load_project(toml)
    t0 = time.perf_counter()
    try:
        run(project, until="register")
    except Exception as exc:  # noqa: BLE001  (a refused camera is a result too)
        return {"error": f"{type(exc).__name__}: {exc}"[:300]}
    path = project.output_dir / "work" / "camera.json"
    info = json.loads(path.read_text())
    m = ground_reprojection(d, Camera.load_json(path))
    return {
        "ground_reproj_median_px": round(m["ground_reproj_median_px"], 4),
        "ground_reproj_p90_px": round(m["ground_reproj_p90_px"], 4),
        "nearer_ground_share": info["match_depth"]["nearer_ground_share"],
        "match_range_m": [round(v, 1) for v in info["match_depth"]["match_range_m"]],
        "near_ground_matches": [h.get("near_ground_matches", 0) for h in info["iterations"]],
        "warnings": len(info["warnings"]),
        "seconds": round(time.perf_counter() - t0, 1),
    }


def main(argv=None) -> int:
    from timelapse_velocity.sample.family import make_family_scene

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--matcher", default="sift", help="registration matcher (default sift)")
    ap.add_argument("--only", help="comma-separated scene names")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    a = ap.parse_args(argv)
    cache = cache_root() / "near_ground"
    rows = []
    with tempfile.TemporaryDirectory(prefix="tlv_near_") as td:
        for spec in scene_specs():
            if a.only and spec.name not in a.only.split(","):
                continue
            scene = cache / spec.name
            if not (scene / "project.toml").exists():
                make_family_scene(spec, scene)
            row = {"scene": spec.name, "range_m": spec.range_m, "focal_px": spec.focal_px}
            row["off"] = register(scene, Path(td), a.matcher, 0)
            if row["off"].get("nearer_ground_share", 0.0) > 0.1 or "error" in row["off"]:
                row["on"] = register(scene, Path(td), a.matcher, 2)
            print(json.dumps(row), file=sys.stderr, flush=True)
            rows.append(row)
    result = {"matcher": a.matcher, "width_px": WIDTH, "scenes": rows}
    text = json.dumps(result, indent=1)
    if a.out:
        a.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
