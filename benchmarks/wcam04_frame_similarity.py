"""Benchmark: how alike the Wcam04 frames of the first batch are on the moving area.

For the 275 moving points of ``tests/test_tracking_real.py`` (the authors' 45x45 grid, zones
from their 3D points): the best NCC of a 21 px window of frame i at the authors' PIPs++
position, searched within +-3 px of that point's PIPs++ position in frame j (grey frames,
TM_CCOEFF_NORMED), median over the points -> the 19 x 19 matrix. Then, with the default KLT
tracks: of the moving points KLT follows in 2022-09-19 (frame 15) and loses in 2022-10-03
(frame 17, after the fog frame), the share whose NCC in frame 17 reaches 0.5 / 0.4 with the
frame-15 window and with the best of the windows of frames 0-15; of those first lost in
2022-07-04 (frame 4), the share reaching 0.5 in frame 5 with frame 3's window and with the
best of frames 0-3.

    PYTHONPATH=core python benchmarks/wcam04_frame_similarity.py [--out FILE]

Needs the real data (``TLV_REAL_DATA`` or ``../shared/real/grabengufer_wcam04``); prints one
JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
from script_io import emit, require_real_data  # benchmarks/ (the script's folder)

TESTS = Path(__file__).resolve().parents[1] / "tests"
sys.path.insert(0, str(TESTS))

HALF, SEARCH = 10, 3  # 21 px windows, +-3 px


def best_ncc(frames, pips, i, j, k) -> float:
    """Best NCC of point k's window of frame i within +-SEARCH px in frame j (NaN: edge)."""
    x, y = np.rint(pips[i, k]).astype(int)
    u, v = np.rint(pips[j, k]).astype(int)
    t = frames[i][y - HALF : y + HALF + 1, x - HALF : x + HALF + 1].astype(np.float32)
    r = HALF + SEARCH
    w = frames[j][v - r : v + r + 1, u - r : u + r + 1].astype(np.float32)
    if t.shape != (2 * HALF + 1,) * 2 or w.shape != (2 * r + 1,) * 2:
        return float("nan")
    return float(cv2.matchTemplate(w, t, cv2.TM_CCOEFF_NORMED).max())


def share(values, threshold) -> float:
    v = np.asarray(values, float)
    return round(float(np.mean(v >= threshold)), 3) if v.size else float("nan")


def main() -> None:
    from conftest import REAL
    from test_tracking_real import analyse, first_batch

    from timelapse_velocity.tracking import make_tracker

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    args = ap.parse_args()
    require_real_data(REAL)
    files, frames, pips = first_batch(REAL)
    moving = np.flatnonzero(analyse(REAL, {})["moving"])
    s = len(frames)
    matrix = np.full((s, s), np.nan)
    for i in range(s):
        for j in range(s):
            if i != j:
                matrix[i, j] = np.nanmedian([best_ncc(frames, pips, i, j, k) for k in moving])
    valid = make_tracker("klt").track(frames, pips[0]).valid[:, moving]
    lost_at_fog = moving[valid[15] & ~valid[17]]
    fog = np.array([[best_ncc(frames, pips, i, 17, k) for i in range(16)] for k in lost_at_fog])
    first_miss = np.argmax(~valid, axis=0)
    lost_at_4 = moving[(first_miss == 4) & ~valid.all(axis=0)]
    light = np.array([[best_ncc(frames, pips, i, 5, k) for i in range(4)] for k in lost_at_4])
    out = {
        "dates": [f.stem[1:7] for f in files],
        "n_moving": len(moving),
        "median_best_ncc": [[round(float(x), 2) for x in row] for row in matrix],
        "klt_seen_in_15": int(valid[15].sum()),
        "klt_seen_in_17": int((valid[15] & valid[17]).sum()),
        "lost_at_17": {
            "n": len(lost_at_fog),
            "frame15_window_ncc>=0.5": share(fog[:, 15], 0.5),
            "frame15_window_ncc>=0.4": share(fog[:, 15], 0.4),
            "best_of_frames_0_15_ncc>=0.5": share(np.nanmax(fog, axis=1), 0.5),
        },
        "first_lost_at_4": {
            "n": len(lost_at_4),
            "frame3_window_ncc_in_5>=0.5": share(light[:, 3], 0.5),
            "best_of_frames_0_3_ncc_in_5>=0.5": share(np.nanmax(light, axis=1), 0.5),
        },
    }
    text = json.dumps(out, indent=1)
    emit(text, args.out)


if __name__ == "__main__":
    main()
