"""Issue 18 acceptance on a small copy of the sample scene (6 frames, 300 grid points):

- a velocity-only reference series of the moving zone (a theodolite-style ``DATE;
  velocity_md`` table made from the scene's true velocity field) and one for the grid tracks
  near a position: reference_comparison.csv, its figure and its report table are written,
  adding the series reruns only validate and export, and the image velocities agree with
  the truth within the stated tolerance;
- the survey written with a mix of +02:00, +01:00 and Z (same instants) gives the same
  validation table as the original (all +02:00).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scene_utils import SAMPLE, quick_scene, requires_sample  # tests/ is on sys.path

from timelapse_velocity.config import load_project
from timelapse_velocity.pipeline import run
from timelapse_velocity.sample.scene import true_velocity_at

pytestmark = [pytest.mark.slow, requires_sample]

N_FRAMES = 6
#: |image - reference| per reference interval, m/day (measured: <= 0.0047 m/day, <= 3.2 %)
TOL_M_PER_DAY = 0.01
TOL_PCT = 6.0


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("refsample") / "scene"
    toml = quick_scene(root, N_FRAMES)
    run(load_project(toml))
    return root, toml


def true_interval_speed(vel: pd.DataFrame, a, b, mask) -> float:
    """Median true 3D speed (m/day) of the selected grid tracks over the image intervals
    inside [a, b] (the field is steady: mean of the speed at the start and end positions)."""
    g = vel[mask & (vel["t_start"] >= a) & (vel["t_end"] <= b)]
    v0 = np.linalg.norm(true_velocity_at(SAMPLE, g["E"], g["N"]), axis=1)
    v1 = np.linalg.norm(true_velocity_at(SAMPLE, g["E"] + g["dx_m"], g["N"] + g["dy_m"]), axis=1)
    return float(np.median(0.5 * (v0 + v1)))


def test_reference_series_compared_with_the_moving_zone(scene):
    root, toml = scene
    vel = pd.read_parquet(root / "out" / "work" / "velocities.parquet")
    grid = (vel["kind"] == "grid") & ~vel["outlier"].astype(bool)
    frames = sorted(vel["t_start"].unique().tolist() + [vel["t_end"].max()])
    # theodolite summary: local dates to the minute, velocity since the previous row
    epochs = [frames[0], frames[2], frames[4], frames[5]]
    moving = grid & (vel["zone"] == "moving")
    lines = ["DATE;velocity_md"] + [f"{epochs[0].tz_convert('Europe/Zurich'):%d.%m.%Y %H:%M};"]
    for a, b in zip(epochs[:-1], epochs[1:]):
        lines.append(
            f"{b.tz_convert('Europe/Zurich'):%d.%m.%Y %H:%M};"
            f"{true_interval_speed(vel, a, b, moving):.4f}"
        )
    (root / "theodolite.csv").write_text("\n".join(lines) + "\n")
    # a point series: interval form, UTC times, the tracks within 25 m of a moving position
    pos = vel.loc[moving, ["E", "N"]].median().to_numpy()
    near = grid & (np.hypot(vel["E"] - pos[0], vel["N"] - pos[1]) <= 25.0)
    a, b = frames[0], frames[-1]
    (root / "point.csv").write_text(
        "point,from,to,v [m/d]\n"
        f"P7,{a.tz_convert('UTC'):%Y-%m-%dT%H:%M:%S.%fZ},{b.tz_convert('UTC'):%Y-%m-%dT%H:%M:%SZ},"
        f"{true_interval_speed(vel, a, b, near):.4f}\n"
    )
    with toml.open("a") as f:
        f.write(
            '\n[[validation.reference]]\npath = "theodolite.csv"\nzone = "moving"\n'
            'name = "theodolite"\n'
            f'\n[[validation.reference]]\npath = "point.csv"\nposition = [{pos[0]:.2f}, '
            f"{pos[1]:.2f}]\nradius_m = 25.0\n"
        )
    results = run(load_project(toml))
    assert [r.name for r in results if r.ran] == ["validate", "export"]
    out = root / "out"
    csv = pd.read_csv(out / "reference_comparison.csv")
    assert csv["series"].tolist() == ["theodolite"] * 3 + ["P7"]
    assert (csv["match"] == "overlap").all() and (csv["coverage"] > 0.99).all()
    assert csv["selection"].iloc[-1].startswith("within 25 m of E")
    diff = csv["diff_m_per_day"].abs()
    pct = csv["diff_pct"].abs()
    print(
        "reference vs image:\n"
        + csv[
            [
                "series",
                "t_start",
                "t_end",
                "v_ref_m_per_day",
                "v_img_m_per_day",
                "diff_m_per_day",
                "diff_pct",
            ]
        ].to_string()
    )
    assert (diff <= TOL_M_PER_DAY).all() and (pct <= TOL_PCT).all()
    assert (out / "figures" / "reference_comparison.png").stat().st_size > 10_000
    report = (out / "report.md").read_text()
    assert "Reference series" in report and "reference_comparison.png" in report


def test_survey_with_mixed_offsets_gives_the_same_validation(scene):
    root, toml = scene
    before = pd.read_parquet(root / "out" / "work" / "validation.parquet")
    assert (before["n_epochs"].iloc[:-1] >= 2).any()
    s = pd.read_csv(SAMPLE / "survey.csv")
    assert s["time"].str.endswith("+02:00").all()
    forms = ["+02:00", "+01:00", "Z"]
    mixed = []
    for i, t in enumerate(pd.to_datetime(s["time"], utc=True)):
        off = forms[i % 3]
        tz = {"+02:00": "Etc/GMT-2", "+01:00": "Etc/GMT-1", "Z": "UTC"}[off]
        text = t.tz_convert(tz).strftime("%Y-%m-%dT%H:%M:%S")
        mixed.append(text + off)
    (root / "survey.csv").unlink()  # a link to the sample's file
    s.assign(time=mixed).to_csv(root / "survey.csv", index=False)
    assert {"+01:00", "Z"} <= {m[-6:] if m[-1] != "Z" else "Z" for m in mixed}
    run(load_project(toml), until="validate")
    after = pd.read_parquet(root / "out" / "work" / "validation.parquet")
    pd.testing.assert_frame_equal(before, after)
