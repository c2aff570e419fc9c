"""Error budget of the moving-zone velocities on scenes with truth: which term dominates?

For each finished scene run (a family scene folder with ``truth/`` and ``out/work/``, as
``bench_scenes.py --workdir DIR`` leaves them), every moving-zone grid velocity (one track,
one interval, not an outlier) is recomputed four ways from the same tracked pixels:

- ``v_pipe``: the run's (tracks3d: registered camera, back-projected onto the cloud);
- ``v_cloud``: the tracked pixels back-projected with the *true* camera onto the cloud
  (a rendering of the cloud from the true camera);
- ``v_surf``: the tracked pixels ray-cast with the true camera onto the true surface;
- ``v_true``: the true motion of the material point over the interval (the point the grid
  query saw at the batch's first frame, moved by the scene's flow field).

Speed terms (m/day; they add up to |v_pipe| - |v_true|): **registration** = |v_pipe| -
|v_cloud|, **back-projection** (the cloud's surface and sampling) = |v_cloud| - |v_surf|,
**image** (tracking + stabilisation) = |v_surf| - |v_true|; and **timing** (the run's
interval length against the true one). In pixels, at both ends of each interval: the
**tracking** error (raw track against the material's true raw position in that frame) and
the **stabilisation** error (the run's correction raw -> reference geometry against the
true one), and the tracking error by frames since the batch's first frame (drift). Per
scene the median absolute value of each term; the dominant one is the largest.

    .venv/bin/python benchmarks/error_budget.py DIR [DIR ...] --out benchmarks/error_budget.json \
        --figure docs/img/error_budget.png

Each DIR is a scene run folder or a folder of them (``s2026-*``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import pandas as pd
from script_io import scene_dirs  # benchmarks/ (the script's folder) is on sys.path

from timelapse_velocity.camera import Camera
from timelapse_velocity.georeference import backproject
from timelapse_velocity.pointcloud import read_pointcloud
from timelapse_velocity.render import render
from timelapse_velocity.sample.scene import _tracer, _View, load_truth

TERMS = ("registration", "backprojection", "image", "timing")
PIXEL_TERMS = ("tracking_px", "stabilisation_px")


def _intervals(work: Path) -> pd.DataFrame:
    """Moving-zone grid intervals with both ends' pixels and 3D points: one row each."""
    vel = pd.read_parquet(work / "velocities.parquet")
    vel = vel[(vel["kind"] == "grid") & (vel["zone"] == "moving") & ~vel["outlier"].astype(bool)]
    t3 = pd.read_parquet(work / "tracks3d.parquet")
    cols = ["batch", "track_id", "time", "frame", "x", "y", "x_raw", "y_raw", "E", "N", "H"]
    t3 = t3[cols]
    first = t3.loc[t3.groupby(["batch", "track_id"])["frame"].idxmin()]
    first = first[["batch", "track_id", "frame", "x", "y"]].rename(
        columns={"frame": "frame0", "x": "x0", "y": "y0"}
    )
    iv = vel[["batch", "track_id", "t_start", "t_end", "dt_days"]]
    for end, t in (("s", "t_start"), ("e", "t_end")):
        side = t3.rename(columns={c: f"{c}_{end}" for c in cols if c not in ("batch", "track_id")})
        iv = iv.merge(
            side, left_on=["batch", "track_id", t], right_on=["batch", "track_id", f"time_{end}"]
        )
    return iv.merge(first, on=["batch", "track_id"]).reset_index(drop=True)


def _ray_cast(model, tracer, cam: Camera, px) -> np.ndarray:
    """(N, 3) LV95 hits of ``cam``'s rays through ``px`` on the true surface (NaN: none)."""
    v = _View(model, tracer, cam, np.asarray(px, float))
    xyz = np.column_stack([v.x + model.E0, v.y + model.N0, v.z])
    xyz[~v.hit] = np.nan
    return xyz


def scene_budget(scene: Path) -> dict:
    """The budget of one scene run (see the module docstring)."""
    work = scene / "out" / "work"
    truth = load_truth(scene)
    model, cams, days = truth["model"], truth["cameras"], truth["days"]
    ref = truth["camera"]
    tracer = _tracer(truth)
    iv = _intervals(work)
    if not len(iv):
        return {"scene": scene.name, "intervals": 0}
    frames = pd.read_parquet(work / "frames.parquet")
    stem_to_truth = {Path(f).stem: i for i, f in enumerate(truth["frames"]["file"])}
    truth_index = {int(r.frame): stem_to_truth.get(str(r.stem), -1) for r in frames.itertuples()}
    fi = {k: iv[f"frame_{k}"].map(truth_index).to_numpy(int) for k in ("s", "e")}
    f0 = iv["frame0"].map(truth_index).to_numpy(int)
    ok = (fi["s"] >= 0) & (fi["e"] >= 0) & (f0 >= 0)
    iv, f0 = iv[ok].reset_index(drop=True), f0[ok]
    fi = {k: v[ok] for k, v in fi.items()}

    px = {k: iv[[f"x_{k}", f"y_{k}"]].to_numpy(float) for k in ("s", "e")}
    pipe = {k: iv[[f"E_{k}", f"N_{k}", f"H_{k}"]].to_numpy(float) for k in ("s", "e")}
    cloud = read_pointcloud(scene / "uav_2022.laz", project_crs="EPSG:2056")
    rendering = render(cloud, ref)
    on_cloud = {
        k: backproject(ref, rendering, px[k], max_reprojection_px=1e9)[["E", "N", "H"]].to_numpy()
        for k in ("s", "e")
    }
    on_surf = {k: _ray_cast(model, tracer, ref, px[k]) for k in ("s", "e")}
    # the material: what the grid query saw at the batch's first frame (reference geometry)
    x0 = _ray_cast(model, tracer, ref, iv[["x0", "y0"]].to_numpy(float))
    true_pos, true_raw = {}, {}
    for k in ("s", "e"):
        dt0 = days[fi[k]] - days[f0]
        pos = np.full((len(iv), 3), np.nan)
        for d in np.unique(dt0):
            m = (dt0 == d) & np.isfinite(x0[:, 0])
            x, y = model.flow(x0[m, 0] - model.E0, x0[m, 1] - model.N0, float(d))
            pos[m] = np.column_stack([x + model.E0, y + model.N0, model.z(x, y)])
        true_pos[k] = pos
        raw = np.full((len(iv), 2), np.nan)
        for f in np.unique(fi[k]):
            m = fi[k] == f
            raw[m] = cams[f].project(pos[m])[0]
        true_raw[k] = raw
    dt_true = days[fi["e"]] - days[fi["s"]]
    dt_run = iv["dt_days"].to_numpy(float)

    def speed(a, b, dt):
        return np.linalg.norm(b - a, axis=1) / dt

    s_pipe = speed(pipe["s"], pipe["e"], dt_run)
    s_pipe_true_dt = speed(pipe["s"], pipe["e"], dt_true)
    s_cloud = speed(on_cloud["s"], on_cloud["e"], dt_true)
    s_surf = speed(on_surf["s"], on_surf["e"], dt_true)
    s_true = speed(true_pos["s"], true_pos["e"], dt_true)
    terms = {
        "timing": s_pipe - s_pipe_true_dt,
        "registration": s_pipe_true_dt - s_cloud,
        "backprojection": s_cloud - s_surf,
        "image": s_surf - s_true,
    }
    total = s_pipe - s_true
    good = np.isfinite(total) & np.all([np.isfinite(v) for v in terms.values()], axis=0)
    ref_true = {k: ref.project(true_pos[k])[0] for k in ("s", "e")}
    raw = {k: iv[[f"x_raw_{k}", f"y_raw_{k}"]].to_numpy(float) for k in ("s", "e")}
    track_px = np.concatenate([np.linalg.norm(raw[k] - true_raw[k], axis=1) for k in ("s", "e")])
    stab_px = np.concatenate(
        [np.linalg.norm((px[k] - raw[k]) - (ref_true[k] - true_raw[k]), axis=1) for k in ("s", "e")]
    )
    lag = np.concatenate([fi[k] - f0 for k in ("s", "e")])  # frames since the batch start
    by_lag = {
        int(g): float(np.nanmedian(track_px[lag == g]))
        for g in np.unique(lag)
        if np.isfinite(track_px[lag == g]).any()
    }
    med_true = float(np.median(s_true[good])) if good.any() else math.nan

    def mabs(v):
        v = np.abs(v[np.isfinite(v)])
        return float(np.median(v)) if v.size else math.nan

    out = {
        "scene": scene.name,
        "intervals": int(good.sum()),
        "true_median_m_per_day": med_true,
        "total_m_per_day": mabs(total[good]),
        **{f"{t}_m_per_day": mabs(terms[t][good]) for t in TERMS},
        "tracking_px": mabs(track_px),
        "stabilisation_px": mabs(stab_px),
        "tracking_px_by_frames_since_start": by_lag,
    }
    out["total_pct"] = 100.0 * out["total_m_per_day"] / med_true if med_true else math.nan
    out["dominant"] = max(TERMS, key=lambda t: out[f"{t}_m_per_day"])
    return out


def markdown(rows: list[dict]) -> list[str]:
    lines = [
        "| scene | intervals | true median m/d | total m/d (%) | registration | "
        "back-projection | image (tracking + stabilisation) | timing | tracking px | "
        "stabilisation px | dominant |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if not r.get("intervals"):
            lines.append(f"| {r['scene']} | 0 |  |  |  |  |  |  |  |  |  |")
            continue
        lines.append(
            f"| {r['scene']} | {r['intervals']} | {r['true_median_m_per_day']:.3f} | "
            f"{r['total_m_per_day']:.4f} ({r['total_pct']:.0f} %) | "
            + " | ".join(f"{r[f'{t}_m_per_day']:.4f}" for t in TERMS)
            + f" | {r['tracking_px']:.2f} | {r['stabilisation_px']:.2f} | {r['dominant']} |"
        )
    return lines


def figure(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in rows if r.get("intervals")]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(9, 3.6), dpi=120)
    w = 0.2
    for i, t in enumerate(("registration", "backprojection", "image")):
        ax.bar(x + (i - 1) * w, [r[f"{t}_m_per_day"] for r in rows], w, label=t)
    ax.plot(x, [r["total_m_per_day"] for r in rows], "k_", ms=18, mew=2, label="total")
    ax.set_xticks(x, [r["scene"] for r in rows], rotation=30, ha="right")
    ax.set_ylabel("median |speed error| (m/day)")
    ax.set_title("Moving-zone velocity error by term (scene family)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+", help="scene run folders or folders of them")
    ap.add_argument("--out", type=Path, help="write the rows (JSON)")
    ap.add_argument("--figure", type=Path, help="write the bar chart (PNG)")
    a = ap.parse_args(argv)
    rows = []
    for d in scene_dirs(a.dirs):
        try:
            rows.append(scene_budget(d))
        except FileNotFoundError as exc:
            rows.append({"scene": d.name, "intervals": 0, "error": str(exc)})
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    print("\n".join(markdown(rows)))
    if a.out:
        a.out.write_text(json.dumps({"rows": rows}, indent=1) + "\n")
    if a.figure:
        figure(rows, a.figure)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
