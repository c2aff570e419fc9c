"""Issue 5 acceptance on the bundled synthetic scene: velocities of the survey points against
the noise-free truth, the stable-zone LoD, theoretical accuracy and validation.

The module fixture runs the pipeline up to ``georeference`` once on a copy of sample_data/
(~2 min of CPU); set ``TLV_SAMPLE_RUN=<out folder of a finished run>`` to reuse one. The
kinematics and validation are then recomputed here with the current modules.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from timelapse_velocity.kinematics import compute_velocities
from timelapse_velocity.validation import (
    read_survey,
    survey_trajectories,
    validate,
    velocity_series,
)
from timelapse_velocity.zones import read_zones

pytestmark = pytest.mark.slow

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"
TZ = "Europe/Zurich"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """Folder holding work/tracks3d.parquet and work/camera.json of a sample run."""
    reuse = os.environ.get("TLV_SAMPLE_RUN")
    if reuse:
        out = Path(reuse)
        if not (out / "work" / "tracks3d.parquet").is_file():
            pytest.fail(f"TLV_SAMPLE_RUN={reuse}: expected work/tracks3d.parquet there")
        return out
    if not (SAMPLE / "project.toml").is_file():
        pytest.skip("sample_data/ is missing")
    from timelapse_velocity.config import load_project
    from timelapse_velocity.pipeline import run

    scene = tmp_path_factory.mktemp("sample") / "scene"
    shutil.copytree(SAMPLE, scene, ignore=shutil.ignore_patterns("out"))
    project = load_project(scene / "project.toml")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run(project, until="georeference")
    return Path(project.output_dir)


@pytest.fixture(scope="module")
def results(run_dir):
    work = Path(run_dir) / "work"
    t3 = pd.read_parquet(work / "tracks3d.parquet")
    cam = json.loads((work / "camera.json").read_text())
    zones = read_zones(SAMPLE / "zones.gpkg", project_crs="EPSG:2056")
    kin = compute_velocities(
        t3,
        zones,
        lod_rule="p95",
        focal_px=cam["focal_px"],
        rmse_px=cam["rmse_px"],
        max_reprojection_px=2.0,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        survey = pd.concat(
            [
                read_survey(SAMPLE / "survey.csv", crs="EPSG:21781", timezone=TZ),
                read_survey(SAMPLE / "gnss.csv", crs="EPSG:2056", timezone=TZ),
            ],
            ignore_index=True,
        )
    truth = pd.read_csv(SAMPLE / "truth" / "survey_truth.csv")
    truth["time"] = pd.to_datetime(truth["time"], utc=True).dt.tz_convert(TZ)
    truth["source"] = "truth"
    return {"t3": t3, "cam": cam, "kin": kin, "survey": survey, "truth": truth}


#: relative window strain above which a survey point's own motion is resolvable by a
#: window tracker only to about that fraction (see _window_strain)
STRAIN_LIMIT = 0.15


@pytest.fixture(scope="module")
def window_strain(results):
    """Per survey point: the largest, over its batches, p90 spread of the true displacement
    across a 21 x 21 px window around it (the LK window) relative to its own displacement.
    A window tracker measures the window's mean motion; where the motion varies across the
    window by this fraction, the point's velocity is known to about that fraction. Sample
    scene, measured: TS04 0.19 / 0.33 (batches 0 / 1), TS01 0.05 / 0.35, TS02 0.16 / 0.15,
    TS03 0.04 / 0.12, GNSS1 0.11 / 0.10, TS05 0.12 / 0.08."""
    from timelapse_velocity.sample.scene import true_pixel_tracks

    t3 = results["t3"]
    ys, xs = np.mgrid[-10:11:2, -10:11:2]
    off = np.column_stack([xs.ravel(), ys.ravel()]).astype(float)
    out = {}
    survey = t3[t3["kind"] == "survey"]
    for (name, _), g in survey.groupby(["name", "batch"]):
        g = g.sort_values("frame")
        frames = sorted(g["frame"].unique())
        q0 = g[["x_raw", "y_raw"]].to_numpy()[:1]
        tr = true_pixel_tracks(SAMPLE, q0 + off, int(frames[0]), [int(f) for f in frames])
        d = tr[-1] - tr[0]
        d = d[np.isfinite(d).all(axis=1)]
        move = np.linalg.norm(np.median(d, axis=0)) if len(d) else 0.0
        if move < 1.0:  # still ground: no strain to speak of
            rel = 0.0
        else:
            rel = np.percentile(np.linalg.norm(d - np.median(d, axis=0), axis=1), 90) / move
        out[name] = max(out.get(name, 0.0), float(rel))
    return out


def _tolerance(lod, v_ref, strain):
    """max(LoD, 15 % of v_ref); 25 % where the window strain exceeds STRAIN_LIMIT."""
    return np.maximum(lod, np.where(np.asarray(strain) > STRAIN_LIMIT, 0.25, 0.15) * v_ref)


def test_survey_point_velocities_match_truth_within_lod_or_15_percent(results, window_strain):
    """Per survey point: mean of its image interval velocities vs the noise-free survey
    speed (survey_truth.csv, epoch-to-epoch chords interpolated to the interval middles),
    within max(LoD, 15 %), or 25 % where the truth varies strongly across the tracking
    window (``window_strain``: TS04, TS01, TS02 on the sample; TS04 measured +13 % with the
    tracker of 2026-12-14 and +16 to +19 % with the cascade of 2026-12-17)."""
    kin, truth = results["kin"], results["truth"]
    lod = kin.settings["lod_m_per_day"]
    assert 0.0 < lod < 0.1  # measured 0.035-0.042 (p95)
    v = kin.velocities[kin.velocities["kind"] == "survey"]
    ts = velocity_series(truth)

    def day(t):
        return (
            pd.DatetimeIndex(t).tz_convert("UTC") - pd.Timestamp(0, tz="UTC")
        ).total_seconds().to_numpy() / 86400.0

    checked = {}
    for pid, g in v.groupby("name"):
        tt = ts[ts["point_id"] == pid]
        tmid = 0.5 * (day(tt["t_start"]) + day(tt["t_end"]))
        imid = 0.5 * (day(g["t_start"]) + day(g["t_end"]))
        v_true = float(np.mean(np.interp(imid, tmid, tt["v_m_per_day"])))
        v_img = float(g["v3d_m_per_day"].mean())
        tol = float(_tolerance(lod, v_true, window_strain.get(pid, 0.0)))
        checked[pid] = (v_img, v_true)
        assert abs(v_img - v_true) <= tol, (pid, v_img, v_true, tol)
    # all eight survey points contribute (the fast GNSS1 / TS05 with fewer intervals where
    # the tracker loses them; see docs/method-velocities.md)
    assert set(checked) == {"GNSS1", "TS01", "TS02", "TS03", "TS04", "TS05", "TS11", "TS12"}
    fast = [p for p, (_, vt) in checked.items() if vt > 0.05]
    rel = np.array([checked[p][0] / checked[p][1] - 1.0 for p in fast])
    assert np.median(np.abs(rel)) < 0.10  # measured median |rel| 0.03


def test_validation_velocities_chained_over_batches_match_truth(results, window_strain):
    """validate(): the survey-point trajectory, batches chained, against the noise-free
    survey (truth) and the noisy survey: v_img within max(LoD, 15 %) of v_ref (25 % where
    the window strain is high, see ``window_strain``). (That chaining removes the re-query
    bias is shown on exact data in test_validation_chain.)"""
    kin = results["kin"]
    lod = kin.settings["lod_m_per_day"]
    traj = survey_trajectories(results["t3"])
    for ref in (results["truth"], results["survey"]):
        val = validate(ref, traj, lod_m_per_day=lod, tolerance_days=3.5, match="nearest")
        pts = val[(val["point_id"] != "MAE") & (val["n_epochs"] >= 2)]
        assert len(pts) >= 6, val[["point_id", "n_epochs", "note"]]
        err = (pts["v_img_m_per_day"] - pts["v_ref_m_per_day"]).abs()
        tol = _tolerance(
            lod,
            pts["v_ref_m_per_day"].to_numpy(),
            [window_strain.get(p, 0.0) for p in pts["point_id"]],
        )
        assert (err <= tol).all(), pts[["point_id", "v_ref_m_per_day", "v_img_m_per_day"]]
        # the stable points TS11 / TS12 are below the LoD and sit within 0.1 m of the survey
        st = pts[pts["point_id"].isin(["TS11", "TS12"])].set_index("point_id")
        assert st["below_lod"].all() and (st["centroid_offset_m"] < 0.1).all()
        # every point's batches were joined (at the shared frame or over a gap)
        assert (pts["unchained_batches"] == 0).all()
        assert (pts["n_batches"] == 2).all()


def test_stable_zone_lod_contains_zero_for_95_percent_of_stable_points(results):
    kin = results["kin"]
    lod = kin.lod
    overall = lod[lod["interval"] == "all"].iloc[0]
    assert overall["method"] == "p95" and overall["n_points"] > 500
    assert overall["lod_m"] == pytest.approx(overall["lod_m_per_day"] * 7.0, rel=0.02)
    per = lod[lod["interval"] != "all"]
    assert len(per) == 20 and (per["lod_m_per_day"] > 0).all()
    # per stable point: the true velocity 0 lies within the LoD (|v| <= LoD) for >= 95 %
    ts = kin.track_summary
    stable = ts[(ts["zone"] == "stable") & (ts["kind"] == "grid")]
    assert len(stable) > 100
    frac = float((stable["v3d_mean_m_per_day"].abs() <= overall["lod_m_per_day"]).mean())
    assert frac >= 0.95, frac  # measured 0.98-1.00
    # also against the truth: every grid track whose true velocity is 0
    from timelapse_velocity.sample.scene import true_velocity_at

    g = ts[ts["kind"] == "grid"]
    vt = np.linalg.norm(true_velocity_at(SAMPLE, g["E_start"], g["N_start"]), axis=1)
    still = g[vt == 0]
    assert len(still) > 1000
    frac0 = float((still["v3d_mean_m_per_day"] <= overall["lod_m_per_day"]).mean())
    assert frac0 >= 0.95, frac0  # measured 0.988-0.994
    # above_lod flags: most true-moving intervals above, few stable ones
    v = kin.velocities
    st_int = v[(v["zone"] == "stable") & (v["kind"] == "grid")]
    assert st_int["above_lod"].mean() <= 0.08  # p95 per interval -> ~5.6 %


def test_theoretical_accuracy_table(results):
    kin, cam = results["kin"], results["cam"]
    acc = kin.accuracy.set_index("zone")
    assert {"moving", "stable", "all"} <= set(acc.index)
    f, rmse = cam["focal_px"], cam["rmse_px"]
    for zone in ("moving", "stable"):
        r = acc.loc[zone]
        # one position's sigma: the registration RMSE and the tracking precision over the
        # surface's footprint, never below the paper's rmse * range / f (the footprint of a
        # surface facing the camera)
        paper = rmse * r["range_median_m"] / f
        print(f"{zone}: sigma median {r['sigma_median_m']:.4f} m, paper's {paper:.4f} m")
        assert r["sigma_median_m"] >= 0.99 * paper
        assert r["reproj_threshold_median_m"] == pytest.approx(
            2.0 * r["range_median_m"] / f, rel=1e-6
        )
    v = kin.velocities
    np.testing.assert_allclose(v["reproj_threshold_m"], 2.0 * v["range_m"] / f, rtol=1e-9)
    np.testing.assert_allclose(v["sigma_v_m_per_day"], v["sigma_m"] / v["dt_days"], rtol=1e-9)
    # the stable area is farther than the moving one (~300 m vs ~180 m)
    assert acc.loc["stable", "range_median_m"] > acc.loc["moving", "range_median_m"]
    # against the truth (stable ground does not move): each stable speed over its own sigma
    st = v[(v["zone"] == "stable") & (v["kind"] == "grid") & ~v["outlier"].astype(bool)]
    ratio = (st["v3d_m_per_day"] / st["sigma_v_m_per_day"]).to_numpy(float)
    ratio = ratio[np.isfinite(ratio)]
    p95 = np.percentile(ratio, 95)
    print(f"stable |v| / sigma_v: median {np.median(ratio):.2f}, p95 {p95:.2f}")
    # here sigma is an upper bound: the registration RMSE (0.34 px against a tracking
    # precision of 0.04 px on the stable ground) is the same in both frames of an interval
    # and mostly cancels (measured median 0.07, p95 0.39)
    assert p95 <= 1.0
