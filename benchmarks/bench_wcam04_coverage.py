"""Benchmark: how many Wcam04 points KLT follows through the first batch, per option change.

The first batch of the real Wcam04 frames (19 weekly images, 2022-06-06 .. 2022-10-10) with
the authors' 45x45 grid as queries (``tests/test_tracking_real.py::analyse``): per variant of
the KLT options (one change at a time from the defaults), the share of the moving- and
stable-area points tracked through all 19 frames (observed, interpolated or filled), the
median stable apparent motion per clear week (px) and the moving tracks' incoherence (median
and 90th percentile over moving point-weeks of |weekly step - median weekly step of the 8
nearest moving points|, raw px; for the filled rows also over the steps that end in a filled
position). The rows of ``FILLED`` have the frames KLT did not track filled from the authors'
PIPs++ tracks (what ``method = "klt+pips2"`` does with the official checkpoint). #17 asks
for >= 60 % of the moving points.

    PYTHONPATH=core python benchmarks/bench_wcam04_coverage.py [--out FILE]

Needs the real data (``TLV_REAL_DATA`` or ``../shared/real/grabengufer_wcam04``); prints one
JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from script_io import emit, require_real_data  # benchmarks/ (the script's folder)

TESTS = Path(__file__).resolve().parents[1] / "tests"
sys.path.insert(0, str(TESTS))

#: the option changes measured (name -> changes to KLTOptions)
VARIANTS: dict[str, dict] = {
    "default": {},
    "recover_ncc 0.4": {"recover_ncc": 0.4},
    "ncc_min 0.3": {"ncc_min": 0.3},
    "fb_max_px 1.5": {"fb_max_px": 1.5},
    "coherence_px 1.5": {"coherence_px": 1.5},
    "coherence_ncc_min 0": {"coherence_ncc_min": 0.0},
    "max_gap 8": {"max_gap": 8},
    "recover_tries 8": {"recover_tries": 8},
    "31 px windows": {"win": 31, "template_half": 15},
    "31 px windows, recover_ncc 0.4": {"win": 31, "template_half": 15, "recover_ncc": 0.4},
    "41 px windows": {"win": 41, "template_half": 20},
    "CLAHE": {"normalize": "clahe"},
}
#: the variants also measured with the gaps filled from the authors' PIPs++ tracks
FILLED = ("default", "31 px windows")


def incoherence(xy: np.ndarray, points: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """(S-1, M) |weekly step - median weekly step of the 8 nearest of the M ``points`` (N,)
    bool| px of the tracks ``xy`` (S, N, 2) (neighbours by their ``queries`` (N, 2) px)."""
    from scipy.spatial import cKDTree

    idx = np.flatnonzero(points)
    _, nbr = cKDTree(queries[idx]).query(queries[idx], k=9)
    step = np.diff(xy[:, idx], axis=0)  # (S-1, M, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # neighbours all lost: NaN
        return np.stack(
            [np.linalg.norm(st - np.nanmedian(st[nbr[:, 1:]], axis=1), axis=1) for st in step]
        )


def row(name: str, changes: dict, r: dict, seconds: float) -> dict:
    """One table row from ``analyse``'s result ``r``."""
    week = r["ours_stable_week"][r["clear_week"]]
    inc = incoherence(r["xy"], r["moving"], r["queries"])
    out = {
        "variant": name,
        "options": changes,
        "tracked_moving": round(float(r["tracked_moving"]), 3),
        "tracked_stable": round(float(r["tracked_stable"]), 3),
        "stable_week_median_px": round(float(np.nanmedian(week)), 3),
        "moving_incoherence_px": [
            round(float(np.nanmedian(inc)), 2),
            round(float(np.nanpercentile(inc, 90)), 2),
        ],
        "seconds": round(seconds, 1),
    }
    filled = r["filled"][1:, r["moving"]]
    if filled.any():
        out["filled_steps_incoherence_px"] = [
            round(float(np.nanmedian(inc[filled])), 2),
            round(float(np.nanpercentile(inc[filled], 90)), 2),
        ]
        out["klt_steps_incoherence_px"] = [
            round(float(np.nanmedian(inc[~filled])), 2),
            round(float(np.nanpercentile(inc[~filled], 90)), 2),
        ]
        out["share_of_moving_positions_filled"] = round(
            float(r["filled"][:, r["moving"]].mean()), 3
        )
    return out


def main() -> None:
    from conftest import REAL
    from test_tracking_real import analyse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    args = ap.parse_args()
    require_real_data(REAL)
    runs = [(name, changes, False) for name, changes in VARIANTS.items()]
    runs += [(f"{name}, filled from PIPs++", VARIANTS[name], True) for name in FILLED]
    rows = []
    for name, changes, fill in runs:
        t0 = time.perf_counter()
        r = analyse(REAL, changes, fill_from_pips=fill)
        rows.append(row(name, changes, r, time.perf_counter() - t0))
        print(json.dumps(rows[-1]), file=sys.stderr)
    inc = incoherence(r["pips"], r["moving"], r["queries"])
    out = {
        "n_moving": int(r["moving"].sum()),
        "n_stable": int(r["stable"].sum()),
        "rows": rows,
        "authors_pips": {
            "stable_week_median_px": round(
                float(np.nanmedian(r["pips_stable_week"][r["clear_week"]])), 3
            ),
            "moving_incoherence_px": [
                round(float(np.nanmedian(inc)), 2),
                round(float(np.nanpercentile(inc, 90)), 2),
            ],
        },
    }
    text = json.dumps(out, indent=1)
    emit(text, args.out)


if __name__ == "__main__":
    main()
