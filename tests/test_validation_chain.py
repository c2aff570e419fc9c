"""Validation: batches chained into one trajectory, survey positions at image times, the
movement comparison over equal time spans (synthetic, known truth)."""

import numpy as np
import pandas as pd
import pytest
from tables import point_rows  # tests/ is on sys.path

from timelapse_velocity.validation import chain_batches, survey_positions_at, validate

TZ = "Europe/Zurich"
V = np.array([0.10, -0.20, -0.05])  # m/day, steady


def weekly(n, start="2022-06-06 12:00"):
    return pd.date_range(start, periods=n, freq="7D", tz=TZ)


def batch_rows(times, p0, batch, t0):
    d = ((times - t0).total_seconds() / 86400.0).to_numpy()
    xyz = p0 + d[:, None] * V
    return point_rows("P", times, xyz, batch=batch)


def two_batches(offset_m, drop_shared=False):
    """Batch 0: frames 0..5 of the true point; batch 1: frames 5..10 re-queried on material
    ``offset_m`` (3-vector) away, moving with the same velocity."""
    t = weekly(11)
    p0 = np.array([2628700.0, 1104700.0, 2850.0])
    b0 = batch_rows(t[:6], p0, 0, t[0])
    b1 = batch_rows(t[5:], p0 + offset_m, 1, t[0])
    if drop_shared:
        b0 = b0.iloc[:-1]
    return pd.concat([b0, b1], ignore_index=True), t, p0


def test_chain_batches_removes_requery_jump_at_shared_frame():
    traj, t, p0 = two_batches(np.array([-0.5, 1.0, 0.3]))
    out, info = chain_batches(traj)
    assert len(out) == 11 and info == {
        "n_batches": 2,
        "bridged": 0,
        "unchained": 0,
        "max_shift_m": pytest.approx(np.sqrt(1.34)),
    }
    d = ((out["time"] - t[0]).dt.total_seconds() / 86400.0).to_numpy()
    np.testing.assert_allclose(out[["E", "N", "H"]].to_numpy(), p0 + d[:, None] * V, atol=1e-9)


def test_chain_batches_bridges_a_gap_with_local_motion():
    traj, t, p0 = two_batches(np.array([0.8, -0.4, 0.2]), drop_shared=True)
    out, info = chain_batches(traj)
    assert info["bridged"] == 1 and info["unchained"] == 0 and len(out) == 11
    d = ((out["time"] - t[0]).dt.total_seconds() / 86400.0).to_numpy()
    np.testing.assert_allclose(out[["E", "N", "H"]].to_numpy(), p0 + d[:, None] * V, atol=1e-6)


def test_validate_chained_velocity_equals_truth_unchained_is_biased():
    # survey every 3 weeks, 2 days after the images; the re-queried batch 1 sits on material
    # 4 days behind the point (the survey epoch nearest the batch start is 4 days early)
    traj, t, p0 = two_batches(-4.0 * V)
    ts = pd.date_range("2022-06-08 12:00", periods=4, freq="21D", tz=TZ)
    d = ((ts - t[0]).total_seconds() / 86400.0).to_numpy()
    xyz = p0 + d[:, None] * V
    survey = point_rows("P", ts, xyz, source="TS")
    v_true = float(np.linalg.norm(V))
    val = validate(survey, traj, lod_m_per_day=0.01, tolerance_days=3.5)
    r = val.iloc[0]
    assert r["n_epochs"] == 4 and r["n_batches"] == 2 and r["unchained_batches"] == 0
    assert r["v_img_m_per_day"] == pytest.approx(v_true, rel=1e-9)
    assert r["v_ref_m_per_day"] == pytest.approx(v_true, rel=1e-9)
    # image epochs 2 days before the survey ones: same span, so span_scale = 1, and the
    # centroid offset is the 2-day lag |2 V|
    assert r["span_scale"] == pytest.approx(1.0)
    assert r["diff_total_m"] == pytest.approx(0.0, abs=1e-6)
    assert r["centroid_offset_m"] == pytest.approx(2 * v_true, rel=1e-6)
    raw = validate(survey, traj, lod_m_per_day=0.01, chain=False).iloc[0]
    assert raw["v_img_m_per_day"] < 0.97 * v_true  # the jump of 4 days of motion


def test_validate_scales_image_movement_to_the_survey_span():
    t = weekly(5)
    p0 = np.array([2628700.0, 1104700.0, 2850.0])
    img = batch_rows(t, p0, 0, t[0])
    # survey at days 1 and 27 (images at 0 and 28 are nearest): spans 26 vs 28 days
    ts = pd.DatetimeIndex([t[0] + pd.Timedelta(days=1), t[4] - pd.Timedelta(days=1)])
    d = ((ts - t[0]).total_seconds() / 86400.0).to_numpy()
    xyz = p0 + d[:, None] * V
    survey = point_rows("P", ts, xyz, source="GNSS")
    r = validate(survey, img, lod_m_per_day=0.01).iloc[0]
    assert r["span_scale"] == pytest.approx(26 / 28)
    assert r["diff_total_m"] == pytest.approx(0.0, abs=1e-6)
    assert r["diff_direction_deg"] == pytest.approx(0.0, abs=1e-4)


def test_survey_positions_at_interpolates_and_extrapolates():
    ts = pd.DatetimeIndex(["2022-06-09 12:00", "2022-06-30 12:00"]).tz_localize(TZ)
    s = pd.DataFrame(
        {
            "point_id": ["A", "A", "B"],
            "time": [ts[0], ts[1], ts[0]],
            "E": [0.0, 2.1, 5.0],
            "N": [0.0, -4.2, 5.0],
            "H": [10.0, 10.0, 1.0],
        }
    )
    q = pd.DatetimeIndex(["2022-06-06 12:00", "2022-06-16 12:00", "2022-08-30 12:00"]).tz_localize(
        TZ
    )
    p = survey_positions_at(s, q, max_extrapolate_days=14)
    a = p[p.point_id == "A"].reset_index(drop=True)
    np.testing.assert_allclose(a.loc[0, ["E", "N"]].astype(float), [-0.3, 0.6])  # 3 d before
    np.testing.assert_allclose(a.loc[1, ["E", "N"]].astype(float), [0.7, -1.4])  # 7 d in
    assert a.loc[0, "extrapolated"] and not a.loc[1, "extrapolated"]
    assert a.loc[0, "gap_days"] == pytest.approx(3.0) and a.loc[1, "gap_days"] == 7.0
    assert np.isnan(a.loc[2, "E"])  # 61 days beyond: not guessed
    b = p[p.point_id == "B"].reset_index(drop=True)
    assert b.loc[0, "E"] == 5.0 and np.isnan(b.loc[2, "E"])  # single epoch: constant
    assert (p["time"].iloc[:3] == q).all() and str(p["time"].dt.tz) == TZ
