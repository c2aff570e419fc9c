"""Incremental runs: images added to a finished run are processed as new batches only."""

from __future__ import annotations

import json
import shutil

import pandas as pd
import pytest

from timelapse_velocity.config import load_project
from timelapse_velocity.pipeline import run

pytestmark = pytest.mark.slow


def _state(project, stage):
    return json.loads((project.work_dir / "state" / f"{stage}.json").read_text())


def test_adding_a_week_processes_only_the_new_batch(sample_dir, tmp_path):
    d = tmp_path / "scene"
    shutil.copytree(sample_dir, d, ignore=shutil.ignore_patterns("out"))
    text = (d / "project.toml").read_text()
    (d / "project.toml").write_text(text.replace("grid_points = 2000", "grid_points = 400"))
    images = sorted((d / "images").glob("*.jpg"))
    held = tmp_path / "held"
    held.mkdir()
    last = images[-1]
    shutil.move(str(last), held / last.name)
    project = load_project(d / "project.toml")
    run(project)
    before = pd.read_parquet(project.work_dir / "tracks.parquet")
    n_batches = before["batch"].nunique()

    shutil.move(str(held / last.name), d / "images" / last.name)  # one more week arrives
    results = {r.name: r for r in run(project)}
    assert not results["register"].ran, "the camera is not registered again"
    assert _state(project, "stabilize")["summary"]["n_computed"] == 1
    tr = _state(project, "track")["summary"]
    assert tr["n_batches_computed"] == 1 and tr["n_batches_reused"] == n_batches - 1
    after = pd.read_parquet(project.work_dir / "tracks.parquet")
    # finished batches are kept as they were; the last batch now reaches the new frame
    keep = before["batch"] < n_batches - 1
    old = before[keep].reset_index(drop=True)
    new = after[after["batch"] < n_batches - 1].reset_index(drop=True)
    pd.testing.assert_frame_equal(old, new)
    assert after["frame"].max() == before["frame"].max() + 1
    vel = pd.read_parquet(project.work_dir / "velocities.parquet")
    assert (
        vel["t_end"].max() > pd.read_parquet(project.work_dir / "frames.parquet")["time"].iloc[-2]
    )
