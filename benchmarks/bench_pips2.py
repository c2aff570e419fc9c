"""CPU time and peak memory of PIPs++ (random weights, official layout) -> JSON on stdout.

Each configuration runs in a fresh subprocess; peak memory is that process's ru_maxrss
(torch allocations are invisible to tracemalloc). Timings are split into the encoder
(per frame) and the refinement (per iteration) so that cheaper runs can be extrapolated:

    total(iters) = S * encoder_s_per_frame + iters * refine_s_per_iter

``--enc-frames K`` (K < S) encodes only K frames, times them and tiles their features to S
frames (the memory of all S feature maps and of the S uint8 frames is still allocated).

    .venv/bin/python benchmarks/bench_pips2.py --sizes 1024x768 2048x1536 --iters 2
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time


def child(cfg: dict) -> dict:
    import torch

    from timelapse_velocity.tracking.pips2.model import Pips2, sample_features

    if cfg.get("threads"):
        torch.set_num_threads(cfg["threads"])
    torch.manual_seed(0)
    w, h = cfg["width"], cfg["height"]
    s, n, iters = cfg["S"], cfg["N"], cfg["iters"]
    model = Pips2(chunk_frames=cfg.get("chunk_frames")).eval()
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rgbs = torch.randint(0, 256, (s, 3, h, w), dtype=torch.uint8)  # as the tracker holds them
    g = int(round(n**0.5))
    ys, xs = torch.meshgrid(torch.linspace(8, h - 9, g), torch.linspace(8, w - 9, g), indexing="ij")
    q = torch.stack([xs.flatten(), ys.flatten()], -1)[:n]
    k = min(cfg.get("enc_frames") or s, s)
    with torch.no_grad():
        t0 = time.perf_counter()
        c0 = time.process_time()
        fm = model.encode(rgbs[:k])
        enc_wall, enc_cpu = time.perf_counter() - t0, time.process_time() - c0
        enc_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        if k < s:  # tile in the channels-last storage the encoder produces
            cl = fm.permute(0, 2, 3, 1)
            fm = cl.repeat((s + k - 1) // k, 1, 1, 1)[:s].contiguous().permute(0, 3, 1, 2)
            del cl
        qs = q / model.stride
        feat0 = sample_features(fm[:1], qs[None])[0]
        t1 = time.perf_counter()
        c1 = time.process_time()
        out = model._refine(fm, qs, feat0, iters, False, None)
        ref_wall, ref_cpu = time.perf_counter() - t1, time.process_time() - c1
    assert torch.isfinite(out).all()
    enc_pf = enc_wall / k
    ref_pi = ref_wall / iters
    return {
        "width": w,
        "height": h,
        "S": s,
        "N": n,
        "iters_run": iters,
        "frames_encoded": k,
        "threads": torch.get_num_threads(),
        "encoder_s_per_frame": round(enc_pf, 3),
        "encoder_cpu_s_per_frame": round(enc_cpu / k, 3),
        "refine_s_per_iter": round(ref_pi, 3),
        "refine_cpu_s_per_iter": round(ref_cpu / iters, 3),
        "measured_wall_s": round(enc_wall + ref_wall, 2),
        "extrapolated_wall_s_iters16": round(s * enc_pf + 16 * ref_pi, 1),
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "rss_after_import_and_model_mib": round(base_rss, 1),
        "peak_rss_after_encoder_mib": round(enc_rss, 1),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["1024x768", "2048x1536"], help="WIDTHxHEIGHT")
    ap.add_argument("--S", type=int, default=19)
    ap.add_argument("--N", type=int, default=2025)
    ap.add_argument("--iters", type=int, default=16)
    ap.add_argument(
        "--enc-frames", type=int, default=None, help="encode only K frames and extrapolate"
    )
    ap.add_argument("--chunk-frames", type=int, default=None)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(child(json.loads(a.child))))
        return 0
    results = []
    for size in a.sizes:
        w, h = (int(v) for v in size.lower().split("x"))
        passed = ("S", "N", "iters", "enc_frames", "chunk_frames", "threads")
        cfg = dict(width=w, height=h, **{k: getattr(a, k) for k in passed})
        proc = subprocess.run(
            [sys.executable, __file__, "--child", json.dumps(cfg)], capture_output=True, text=True
        )
        if proc.returncode != 0:
            results.append({"size": size, "error": proc.stderr.strip().splitlines()[-1:]})
        else:
            results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    print(json.dumps({"device": "cpu", "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
