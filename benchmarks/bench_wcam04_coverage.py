"""Benchmark: how many Wcam04 points KLT follows through the first batch, per option change.

The first batch of the real Wcam04 frames (19 weekly images, 2022-06-06 .. 2022-10-10) with
the authors' 45x45 grid as queries (``tests/test_tracking_real.py::analyse``): per variant of
the KLT options (one change at a time from the defaults), the share of the moving- and
stable-area points tracked through all 19 frames (observed or interpolated) and the median
stable apparent motion per clear week (px). #17 asks for >= 60 % of the moving points.

    PYTHONPATH=core python benchmarks/bench_wcam04_coverage.py [--out FILE]

Needs the real data (``TLV_REAL_DATA`` or ``../shared/real/grabengufer_wcam04``); prints one
JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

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


def main() -> None:
    from conftest import REAL
    from test_tracking_real import analyse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    args = ap.parse_args()
    if not (REAL / "images").is_dir():
        sys.exit(f"real data not found at {REAL}: set TLV_REAL_DATA")
    rows = []
    for name, changes in VARIANTS.items():
        t0 = time.perf_counter()
        r = analyse(REAL, changes)
        week = r["ours_stable_week"][r["clear_week"]]
        rows.append(
            {
                "variant": name,
                "options": changes,
                "tracked_moving": round(float(r["tracked_moving"]), 3),
                "tracked_stable": round(float(r["tracked_stable"]), 3),
                "stable_week_median_px": round(float(np.nanmedian(week)), 3),
                "seconds": round(time.perf_counter() - t0, 1),
            }
        )
        print(json.dumps(rows[-1]), file=sys.stderr)
    out = {"n_moving": int(r["moving"].sum()), "n_stable": int(r["stable"].sum()), "rows": rows}
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
