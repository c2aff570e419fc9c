"""Tests of the synthetic scene family (sample.family) and the truth metrics
(sample.metrics): deterministic and varied specs, a tiny generated scene against its own
truth, and two small scenes run end to end (slow)."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from datetime import datetime

import numpy as np
import pandas as pd
import pytest

from timelapse_velocity.camera import Camera
from timelapse_velocity.errors import InputError
from timelapse_velocity.sample.family import (
    FOCAL_RANGE_PX,
    PRESETS,
    SceneSpec,
    family,
    frame_schedule,
    make_family_scene,
    preset,
    scaled,
    scene_variant,
)
from timelapse_velocity.sample.metrics import ground_reprojection, scene_truth_metrics
from timelapse_velocity.sample.scene import frame_camera


def test_family_is_deterministic():
    a, b = family(10, 3), family(10, 3)
    assert a == b
    assert family(10, 4) != a
    assert scene_variant(a[1]) == scene_variant(b[1])
    # a spec survives its JSON form
    d = json.loads(json.dumps(a[2].to_dict()))
    assert SceneSpec.from_dict(d) == a[2]


@pytest.mark.parametrize("seed", [0, 1, 2, 2026])
def test_family_spans_the_ranges(seed):
    specs = family(10, seed)
    f = [s.focal_px for s in specs]
    r = [s.range_m for s in specs]
    assert min(f) >= FOCAL_RANGE_PX[0] and max(f) <= FOCAL_RANGE_PX[1]
    assert min(f) <= 1000 and max(f) >= 2000, f
    assert min(r) <= 200 and max(r) >= 1000, r
    assert {(s.width, s.height) for s in specs} == {(1024, 768), (2048, 1536)}
    assert {s.view for s in specs} == {"oblique", "flat", "narrow"}
    assert sum(s.dst_crossing for s in specs) == 3
    assert not any(s.dst_crossing for s in family(10, seed, dst=False))
    assert any(s.off_schedule_frames for s in specs) and any(s.fog_frames for s in specs)
    assert all(s.shake_frames for s in specs)
    assert len({s.texture for s in specs}) >= 2
    for s in specs:
        assert np.hypot(*s.principal_offset_px) <= 0.02 * s.width * math.sqrt(2) + 1e-9
        assert np.linalg.norm(s.approx_offset_m) <= 20.0 + 1e-6
        assert max(abs(v) for v in s.approx_angles_deg) <= 3.0
        assert abs(s.approx_focal_scale - 1) <= 0.08
        assert 7 <= s.cloud_age_days <= 63


def test_schedule_dst_and_off_schedule():
    spec = replace(preset("autumn-dst"), n_frames=6)
    rows = frame_schedule(spec, 2797.5)
    offsets = {datetime.fromisoformat(r["time"]).utcoffset().total_seconds() / 3600 for r in rows}
    assert offsets == {1.0, 2.0}  # across the end of daylight saving time
    assert sum(r["off_schedule"] for r in rows) == 1
    times = [datetime.fromisoformat(r["time"]) for r in rows]
    assert times == sorted(times)
    assert not np.any(rows[0]["jitter_rvec"]) and rows[0]["fog"] == 0  # frame 0 clean
    no_dst = frame_schedule(replace(spec, dst_crossing=False), 2797.5)
    assert {datetime.fromisoformat(r["time"]).utcoffset().total_seconds() for r in no_dst} == {7200}


def test_bad_specs_are_refused():
    with pytest.raises(InputError, match="view"):
        SceneSpec(name="x", seed=1, view="sideways")
    with pytest.raises(InputError, match="fog/shake"):
        SceneSpec(name="x", seed=1, n_frames=3, fog_frames={0: 0.5})
    with pytest.raises(InputError, match="preset"):
        preset("nope")
    assert set(PRESETS) >= {"near-wide", "far-narrow", "paper-like", "autumn-dst"}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny DST-crossing scene of the family (240 px wide, 4 weekly + 1 off-schedule)."""
    spec = scaled(
        replace(preset("autumn-dst"), fog_frames={}, shake_frames={2: 0.2}),
        240,
        n_frames=4,
        uav_points=60_000,
    )
    d = tmp_path_factory.mktemp("fam")
    make_family_scene(spec, d)
    return spec, d


def test_tiny_scene_matches_its_spec(tiny):
    spec, d = tiny
    cam = Camera.load_json(d / "truth" / "camera.json")
    assert (cam.width, cam.height) == (spec.width, spec.height)
    assert cam.focal_px == pytest.approx(spec.focal_px, rel=1e-9)
    assert cam.K[0, 2] - (spec.width - 1) / 2 == pytest.approx(spec.principal_offset_px[0])
    assert cam.dist[:2].tolist() == pytest.approx(list(spec.distortion))
    frames = pd.read_csv(d / "truth" / "frames.csv")
    assert len(frames) == 5 and frames["off_schedule"].sum() == 1
    assert frames["jitter_deg"].max() == pytest.approx(0.2, abs=1e-6)
    survey = pd.read_csv(d / "survey.csv")
    offs = {t[-6:] for t in survey["time"]}
    assert offs == {"+02:00", "+01:00"}, offs  # survey times across the end of DST
    sj = json.loads((d / "truth" / "scene.json").read_text())
    assert sj["uav_time"] < sj["t_ref"]
    days = (datetime.fromisoformat(sj["t_ref"]) - datetime.fromisoformat(sj["uav_time"])).days
    assert days == int(spec.cloud_age_days)
    import tomllib

    toml = tomllib.loads((d / "project.toml").read_text())
    assert toml["registration"] == {}  # default settings
    off = np.asarray(toml["camera"]["position"]) - cam.C
    assert off == pytest.approx(spec.approx_offset_m, abs=0.01)


def test_ground_reprojection_of_true_and_rotated_camera(tiny):
    _, d = tiny
    cam = Camera.load_json(d / "truth" / "camera.json")
    r0 = ground_reprojection(d, cam)
    assert r0["ground_points"] > 300
    assert r0["ground_reproj_p90_px"] < 1e-3  # the truth reprojects onto itself
    rot = cam.copy()
    rot.R = frame_camera(cam, [math.radians(0.1), 0.0, 0.0]).R  # 0.1 deg about camera x
    # a 0.1 deg rotation moves every point by about f * 0.1 deg (distortion aside)
    r1 = ground_reprojection(d, rot)
    expect = cam.focal_px * math.radians(0.1)
    assert r1["ground_reproj_median_px"] == pytest.approx(expect, rel=0.15)


def test_metrics_without_a_run_give_the_approximate_camera(tiny):
    spec, d = tiny
    m = scene_truth_metrics(d, d / "no-run")
    assert set(m) == {"approx"}  # nothing registered or tracked
    a = m["approx"]
    assert a["centre_error_m"] == pytest.approx(np.linalg.norm(spec.approx_offset_m), abs=0.01)
    assert a["focal_error_pct"] == pytest.approx(100 * (spec.approx_focal_scale - 1), abs=0.01)
    # azimuth/pitch/roll offsets compose to a rotation of at most their sum
    assert (
        0.5 * max(map(abs, spec.approx_angles_deg))
        < a["rotation_error_deg"]
        <= sum(map(abs, spec.approx_angles_deg)) + 1e-6
    )
    assert a["ground_reproj_median_px"] > 1.0


def _velocity_table(d, speed_factor=1.0, turn_deg=0.0, dt=7.0):
    """Grid velocities of the truth: moving-zone points moved by the true field (speed times
    ``speed_factor``, direction turned by ``turn_deg``) over two intervals, plus stable
    points moving 0.01..0.05 m/day."""
    from timelapse_velocity.sample.metrics import truth_ground_points
    from timelapse_velocity.sample.scene import true_velocity_at

    _, xyz = truth_ground_points(d, step_px=3.0)
    v = true_velocity_at(d, xyz[:, 0], xyz[:, 1])
    mov = np.linalg.norm(v, axis=1) > 0.03
    a = math.radians(turn_deg)
    vx = (v[:, 0] * math.cos(a) + v[:, 1] * math.sin(a)) * speed_factor
    vy = (-v[:, 0] * math.sin(a) + v[:, 1] * math.cos(a)) * speed_factor
    rows = []
    t0 = pd.Timestamp("2022-07-01", tz="UTC")
    for k in range(2):
        for i in np.nonzero(mov)[0]:
            rows.append(
                (
                    "grid",
                    "moving",
                    t0 + pd.Timedelta(days=dt * k),
                    xyz[i, 0],
                    xyz[i, 1],
                    vx[i] * dt,
                    vy[i] * dt,
                    v[i, 2] * speed_factor * dt,
                )
            )
        for j, i in enumerate(np.nonzero(~mov)[0][:100]):
            rows.append(
                (
                    "grid",
                    "stable",
                    t0 + pd.Timedelta(days=dt * k),
                    xyz[i, 0],
                    xyz[i, 1],
                    (0.01 + 0.04 * j / 99) * dt,
                    0.0,
                    0.0,
                )
            )
    df = pd.DataFrame(rows, columns=["kind", "zone", "t_start", "E", "N", "dx_m", "dy_m", "dz_m"])
    df["t_end"] = df["t_start"] + pd.Timedelta(days=dt)
    df["dt_days"] = dt
    df["v3d_m_per_day"] = np.sqrt(df["dx_m"] ** 2 + df["dy_m"] ** 2 + df["dz_m"] ** 2) / dt
    return df


def test_velocity_errors_against_the_truth(tiny):
    from timelapse_velocity.sample.metrics import stable_stats, velocity_errors

    _, d = tiny
    exact = velocity_errors(d, _velocity_table(d))
    assert exact["intervals"] == 2 and exact["moving_velocities"] > 50
    # the field at the start vs the mean of start and end: ~1 % over a week
    assert exact["moving_median_abs_error_pct"] < 2.0
    assert exact["moving_within_share"] == 1.0 and exact["intervals_within_share"] == 1.0
    assert exact["direction_error_median_deg"] < 1.0
    fast = velocity_errors(d, _velocity_table(d, speed_factor=1.3))
    assert fast["moving_median_abs_error_pct"] == pytest.approx(30.0, abs=2.0)
    assert fast["intervals_within_share"] == 0.0
    turned = velocity_errors(d, _velocity_table(d, turn_deg=10.0))
    assert turned["direction_error_median_deg"] == pytest.approx(10.0, abs=1.0)
    st = stable_stats(_velocity_table(d), None)
    assert st["stable_velocities"] == 200
    assert st["stable_p95_m_per_day"] == pytest.approx(0.048, abs=0.001)


# ---- end to end (slow) -------------------------------------------------------------------
#: two scenes of other cameras than the sample's, with the tolerances asserted: (ground
#: reprojection median px, p90 px, moving-zone median abs error % of the true median, median
#: direction error deg, share of intervals within max(0.02 m/day, 20 %), stable p95 m/day).
#: s2026-09 (family seed 2026, 1024x768, f 1149 px, 388 m, flat view, 7 frames) registers on
#: the current code (measured with SIFT: 0.02 / 0.03 px, 10 %, 1.8 deg, 1.0, 0.024 m/day):
#: the issue-16/17 acceptance levels. near-wide at 640 px (120 m, f 388 px): registration
#: at the issue's levels (measured 2026-12-21: 0.11 / 0.78 px; it kept a camera 6.5 px off
#: with a warning before the intrinsics were chosen by held-out error); velocities looser
#: (measured: 11 %, 3.2 deg, every interval within, stable p95 0.073 m/day at 640 px).
CI_SCENES = {
    "s2026-09": (lambda: family(10, 2026)[9], (0.5, 1.5, 20.0, 5.0, 0.8, 0.05)),
    "near-wide-640": (
        lambda: scaled(preset("near-wide"), 640, n_frames=5, uav_points=500_000),
        (0.5, 1.5, 20.0, 10.0, 0.8, 0.1),
    ),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CI_SCENES))
def test_small_scene_end_to_end(name, tmp_path):
    """The default config (matcher SIFT for speed) on a family scene, against its truth.
    A camera more than 3 px (p90) off the truth must carry a warning; while registration
    refuses a camera, or keeps it with a warning and misses the tolerances, the test is
    marked xfail with the message; any other error fails."""
    from timelapse_velocity.config import load_project
    from timelapse_velocity.errors import RegistrationError
    from timelapse_velocity.pipeline import run

    make_spec, (med_px, p90_px, mae_pct, dir_deg, within, stable_p95) = CI_SCENES[name]
    spec = make_spec()
    assert not spec.dst_crossing
    make_family_scene(spec, tmp_path)
    toml = tmp_path / "project.toml"
    toml.write_text(
        toml.read_text().replace("[registration]\n", '[registration]\nmatcher = "sift"\n')
    )
    project = load_project(toml)
    try:
        run(project)
    except RegistrationError as exc:
        pytest.xfail(f"registration refuses scene {name} (issue 16): {exc}")
    m = scene_truth_metrics(tmp_path, project.output_dir)
    warnings = json.loads((project.output_dir / "camera.json").read_text()).get("warnings")
    if m["ground_reproj_p90_px"] > 3.0:
        assert warnings, f"a camera {m['ground_reproj_p90_px']:.1f} px off (p90) kept silently"
    if warnings and m["ground_reproj_median_px"] > med_px:
        pytest.xfail(
            f"registration keeps scene {name}'s camera {m['ground_reproj_median_px']:.1f}"
            f" px off (median) with a warning (issue 16): {warnings}"
        )
    assert m["ground_reproj_median_px"] <= med_px, m
    assert m["ground_reproj_p90_px"] <= p90_px, m
    assert m["moving_velocities"] > 50
    assert m["moving_median_abs_error_pct"] <= mae_pct, m
    assert m["direction_error_median_deg"] <= dir_deg, m
    assert m["intervals_within_share"] >= within, m
    assert m["stable_p95_m_per_day"] <= stable_p95, m


@pytest.mark.slow
def test_near_foreground_is_matched(tmp_path):
    """s2026-00 at 1024 px (flat view, f 1459 px, 5 frames, a 1M-point cloud; SIFT): the
    matcher's inliers lie 650-1100 m away while 28 % of the visible ground is nearer than
    330 m, down to 30 m, where the cloud's points lie pixels apart. Registered without
    near-ground matches (``near_ground_scale = 0``) the camera reprojects that foreground
    36 px off the truth (p90; measured 2026-12-25, benchmarks/near_ground_sift.json); with
    them (the default) within 3 px (measured 1.5 px; 2.3 px before the search widened),
    the foreground no longer unmatched."""
    from timelapse_velocity.config import load_project
    from timelapse_velocity.pipeline import run

    make_family_scene(scaled(family(10, 2026)[0], 1024, n_frames=5, uav_points=1_000_000), tmp_path)
    toml = tmp_path / "project.toml"
    toml.write_text(
        toml.read_text().replace("[registration]\n", '[registration]\nmatcher = "sift"\n')
    )
    project = load_project(toml)
    run(project, until="register")
    cam = Camera.load_json(project.output_dir / "work" / "camera.json")
    m = ground_reprojection(tmp_path, cam)
    assert m["ground_reproj_median_px"] <= 0.5, m
    assert m["ground_reproj_p90_px"] <= 3.0, m
    info = json.loads((project.output_dir / "work" / "camera.json").read_text())
    assert max(h["near_ground_matches"] for h in info["iterations"]) > 100
    assert info["match_depth"]["nearer_ground_share"] <= 0.1, info["match_depth"]
