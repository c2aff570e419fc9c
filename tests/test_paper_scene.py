"""The paper-sized benchmark scene's generator (benchmarks/bench_paper_run.py), at 1/8 size."""

from __future__ import annotations

import tomllib

import cv2
import laspy
import numpy as np

from timelapse_velocity.sample import outputs as so
from timelapse_velocity.sample import scene as syn


def test_paper_scene_constants():
    names = "n_frames width height uav_points grid_points batch_frames".split()
    assert syn.PAPER_SCENE == dict(zip(names, (20, 2048, 1536, 10_000_000, 2025, 19)))
    kw = syn.paper_scene_kwargs(0.125, n_frames=2)
    assert (kw["width"], kw["height"], kw["n_frames"]) == (256, 192, 2)
    assert kw["uav_points"] == 156_250 and kw["grid_points"] == 2025


def test_spacing_for_points_picks_the_closest_count():
    mask = np.zeros((60, 80), bool)
    mask[20:40, 25:55] = True
    vis = {"mask": mask, "cell": 5.0}
    cells = int(so.uav_cells(vis).sum())
    for target in (10_000, 1_000_000, 10_000_000):
        per = round(5.0 / so.spacing_for_points(vis, target))
        best = min(range(1, 200), key=lambda p: abs(p * p * cells - target))
        assert per == best


def test_reduced_paper_scene(tmp_path):
    summary = syn.make_paper_scene(tmp_path, scale=0.125, n_frames=2)
    images = sorted((tmp_path / "images").glob("*.jpg"))
    assert len(images) == 2
    assert all(cv2.imread(str(p)).shape == (192, 256, 3) for p in images)
    with laspy.open(str(tmp_path / "uav_2022.laz")) as f:
        n = int(f.header.point_count)
    assert n == summary["uav"]["n_points"]
    # the count is per**2 points in each covered 5 m cell, per = 5 m / spacing
    per = round(5.0 / summary["uav"]["spacing_m"])
    assert n % (per * per) == 0
    cells = n // (per * per)
    assert abs(per * per * cells - 156_250) <= min(
        abs(p * p * cells - 156_250) for p in (per - 1, per + 1)
    )
    toml = tomllib.loads((tmp_path / "project.toml").read_text())
    assert toml["tracking"]["grid_points"] == 2025
    assert toml["tracking"]["batch_frames"] == 19
    assert toml["registration"]["matcher"] == "sift"
    assert toml["registration"]["iterations"] == 3
