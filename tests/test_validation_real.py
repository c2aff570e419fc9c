"""Validation on the real Grabengufer data: the permanent GNSS on the boulder (Fixed_GPS.csv,
X = northing) against the image-derived trajectory of the boulder from the authors' 3D
points (the id nearest the antenna). Skips when the data folder is absent."""

import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import REAL as REAL_DATA  # tests/ is on sys.path

from timelapse_velocity.validation import read_survey, survey_positions_at, validate

REAL = REAL_DATA
pytestmark = [
    pytest.mark.real,
    pytest.mark.skipif(
        not (REAL / "Fixed_GPS.csv").exists() or not (REAL / "authors_3d").is_dir(),
        reason=f"real data {REAL} absent",
    ),
]
COLS = {"time": ["DATE", "TIME GPS"], "E": "Y", "N": "X", "H": "H"}


def authors_tracks():
    sys.path.insert(0, str(Path(__file__).parent))
    from test_kinematics import authors_tracks3d

    return authors_tracks3d()


def test_real_gnss_boulder_against_authors_trajectory():
    gnss = read_survey(
        REAL / "Fixed_GPS.csv",
        crs="EPSG:2056",
        columns=COLS,
        time_format="%d/%m/%Y %H:%M",
        source="GNSS",
        timezone="UTC",
    )
    tracks = authors_tracks()  # 19 weekly frames, 2022-06-06..10-10
    t0, t1 = tracks["time"].min(), tracks["time"].max()
    antenna = survey_positions_at(gnss, [t0]).iloc[0]  # antenna at the first image
    assert antenna["gap_days"] == pytest.approx(6.1, abs=0.1)  # 31/05 12:29 UTC row
    f1 = tracks[(tracks["frame"] == 0) & tracks["valid"]]
    d = np.linalg.norm(
        f1[["E", "N", "H"]].to_numpy(float) - antenna[["E", "N", "H"]].to_numpy(float), axis=1
    )
    best = f1.iloc[int(np.argmin(d))]
    assert int(best["track_id"]) == 610 and d.min() == pytest.approx(10.02, abs=0.05)
    traj = tracks[(tracks["track_id"] == best["track_id"]) & tracks["valid"]]
    assert len(traj) == 19
    traj = pd.DataFrame(
        {"point_id": "GNSS", "time": traj["time"], "E": traj["E"], "N": traj["N"], "H": traj["H"]}
    )
    summer = gnss[
        (gnss["time"] >= t0 - pd.Timedelta(days=3.5))
        & (gnss["time"] <= t1 + pd.Timedelta(days=3.5))
    ]
    assert len(summer) == 8  # 15/06 .. 01/10/2022, twice a month
    val = validate(summer, traj, lod_m_per_day=0.0089, tolerance_days=3.5)
    r = val.iloc[0]
    assert r["n_epochs"] == 8 and r["max_match_gap_days"] < 3.5
    # reference: the GNSS chord 15/06 -> 01/10/2022 from the raw file (X = northing)
    raw = pd.read_csv(REAL / "Fixed_GPS.csv", encoding="utf-8-sig")
    a, b = raw[raw["DATE"] == "15/06/2022"].iloc[0], raw[raw["DATE"] == "01/10/2022"].iloc[0]
    chord = np.linalg.norm([b["Y"] - a["Y"], b["X"] - a["X"], b["H"] - a["H"]])
    days = (r["last"] - r["first"]).total_seconds() / 86400.0
    assert r["v_ref_m_per_day"] == pytest.approx(chord / days, rel=0.03)  # 0.0228 m/day
    assert 0.02 < r["v_ref_m_per_day"] < 0.025
    # image side: the authors' nearest-point assignment quantises the boulder's positions
    # (it jumps between a few cloud points 10 m from the antenna): 0.008 m/day, a third of
    # the GNSS, at 59 deg; the row is reported, not "agreement"
    assert r["v_img_m_per_day"] == pytest.approx(0.0084, abs=0.001)
    assert r["diff_direction_deg"] == pytest.approx(59.4, abs=1.0)
    assert r["centroid_offset_m"] == pytest.approx(10.9, abs=0.2)
    assert r["sd_line_ref_m"] < 0.05 < r["sd_line_img_m"]  # GNSS straight, image jumpy
    assert val.iloc[-1]["point_id"] == "MAE"
