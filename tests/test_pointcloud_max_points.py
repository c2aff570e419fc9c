"""pointcloud.max_points: a seeded random subsample, chosen while reading, reported."""

from __future__ import annotations

import logging

import numpy as np

from timelapse_velocity import pointcloud as pcmod
from timelapse_velocity.config import load_project
from timelapse_velocity.pipeline import Context
from timelapse_velocity.pipeline.inputs import load_pointcloud
from timelapse_velocity.pointcloud import PointCloud, read_pointcloud, write_las


def _laz(path, n=1000, seed=4):
    rng = np.random.default_rng(seed)
    xyz = np.array([2628600.0, 1104500.0, 2750.0]) + rng.uniform(0, 100, (n, 3))
    cloud = PointCloud(xyz, rng.integers(0, 256, (n, 3)).astype(np.uint8), "EPSG:2056")
    write_las(path, cloud)
    return read_pointcloud(path)  # the full cloud as stored (1 mm LAS scale)


def test_read_with_max_points_is_the_seeded_subsample_chunk_by_chunk(tmp_path, monkeypatch):
    full = _laz(tmp_path / "c.laz")
    monkeypatch.setattr(pcmod, "CHUNK_POINTS", 77)  # the subset spans many chunks
    sub = read_pointcloud(tmp_path / "c.laz", max_points=123)
    assert len(sub) == 123 and sub.n_source == 1000 and full.n_source == 1000
    ref = full.subsample(123, seed=0)  # the same selection as reading everything first
    np.testing.assert_array_equal(sub.xyz, ref.xyz)
    np.testing.assert_array_equal(sub.rgb, ref.rgb)
    again = read_pointcloud(tmp_path / "c.laz", max_points=123)
    np.testing.assert_array_equal(again.xyz, sub.xyz)  # reproducible
    other = read_pointcloud(tmp_path / "c.laz", max_points=123, seed=1)
    assert not np.array_equal(other.xyz, sub.xyz)
    # every kept point is a point of the file with its own colour
    rows = {tuple(p): tuple(c) for p, c in zip(full.xyz, full.rgb)}
    assert all(rows[tuple(p)] == tuple(c) for p, c in zip(sub.xyz, sub.rgb))
    assert len(read_pointcloud(tmp_path / "c.laz", max_points=5000)) == 1000  # below: all


def test_load_pointcloud_applies_and_reports_max_points(tmp_path, caplog):
    _laz(tmp_path / "c.laz")
    (tmp_path / "project.toml").write_text(
        "[camera]\nposition = [2628650.0, 1104550.0, 2800.0]\nfocal_px = 800\n"
        '[pointcloud]\npath = "c.laz"\nmax_points = 250\n'
    )
    ctx = Context(load_project(tmp_path / "project.toml", check_files=False))
    with caplog.at_level(logging.INFO, logger="timelapse_velocity.pipeline.inputs"):
        cloud = load_pointcloud(ctx)
    assert len(cloud) == 250 and ctx.cache["pointcloud_counts"] == (250, 1000)
    assert "250 of 1000 points kept" in caplog.text
