"""Image-plane mode (no point cloud): pixel velocities, image-plane rasters, zone relabelling
of cached batches, and the sample run without and then with its point cloud (issue 18,
item 4)."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import rasterio

from timelapse_velocity.config import load_project
from timelapse_velocity.errors import ConfigError, InputError
from timelapse_velocity.export.image_plane import write_pixel_rasters
from timelapse_velocity.image_plane import pixel_velocities
from timelapse_velocity.tracking_stage import TrackBatch, relabel_rows, track_batch

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"
TZ = "Europe/Zurich"


def _tracks(n_frames=3, step=(0.5, -2.0), days=7.0):
    """Two tracks: id 1 moves by ``step`` px per frame, id 2 stands still."""
    t0 = pd.Timestamp("2022-06-27 12:00", tz=TZ)
    rows = []
    for f in range(n_frames):
        for tid, (x0, y0), v in ((1, (100.0, 50.0), step), (2, (10.0, 20.0), (0.0, 0.0))):
            rows.append(
                dict(
                    track_id=tid,
                    batch=0,
                    kind="grid",
                    name="",
                    frame=f,
                    time=t0 + pd.Timedelta(days=days * f),
                    x=x0 + v[0] * f,
                    y=y0 + v[1] * f,
                    valid=True,
                    image_zone="unassigned",
                )
            )
    return pd.DataFrame(rows)


def test_pixel_velocities_of_known_motion():
    pv = pixel_velocities(_tracks())
    assert len(pv) == 4
    m = pv[pv["track_id"] == 1]
    np.testing.assert_allclose(m["v_px_per_day"], np.hypot(0.5, 2.0) / 7.0, rtol=1e-12)
    np.testing.assert_allclose(m["vy_px_per_day"], -2.0 / 7.0, rtol=1e-12)
    np.testing.assert_allclose(m["direction_deg"], np.degrees(np.arctan2(0.5, 2.0)))  # up, right
    assert (pv.loc[pv["track_id"] == 2, "v_px_per_day"] == 0).all()
    assert str(pv["t_start"].dt.tz) == TZ and (pv["dt_days"] == 7.0).all()
    t = _tracks()
    t.loc[(t["track_id"] == 1) & (t["frame"] == 1), "valid"] = False
    assert (pixel_velocities(t)["track_id"] == 1).sum() == 0  # both intervals touch it
    assert not pv["interpolated"].any() and not pv["filled"].any()  # no flags column
    t = _tracks().assign(flags=0)
    t.loc[(t["track_id"] == 2) & (t["frame"] == 2), "flags"] = 16 | 8  # filled, fb_fail
    pv = pixel_velocities(t).set_index(["track_id", "t_start"]).sort_index()
    assert pv["filled"].tolist() == [False, False, False, True]  # track 2, frames 1-2
    assert not pv["interpolated"].any()


def test_pixel_velocities_over_several_frames():
    """interval_frames = 2 over 7 frames: frames 0-2, 2-4 and 4-6 (14 days each), the same
    velocity; a missing middle frame does not matter, a missing end drops that interval."""
    t = _tracks(n_frames=7)
    pv = pixel_velocities(t, interval_frames=2)
    m = pv[pv["track_id"] == 1]
    assert len(m) == 3 and (m["dt_days"] == 14.0).all()
    np.testing.assert_allclose(m["v_px_per_day"], np.hypot(0.5, 2.0) / 7.0, rtol=1e-12)
    t.loc[(t["track_id"] == 1) & (t["frame"] == 1), "valid"] = False  # inside 0-2
    t.loc[(t["track_id"] == 1) & (t["frame"] == 4), "valid"] = False  # end of 2-4, start of 4-6
    assert len(pixel_velocities(t, interval_frames=2).query("track_id == 1")) == 1
    with pytest.raises(InputError, match="interval_frames"):
        pixel_velocities(t, interval_frames=0)


def test_pixel_rasters_are_monthly_medians_in_pixel_coordinates(tmp_path):
    # intervals 27.6.-4.7. (both months) and 4.7.-11.7. (July), track 1 from y 50 to 30 to 10
    pv = pixel_velocities(_tracks(n_frames=3, step=(0.5, -20.0)))
    paths = write_pixel_rasters(tmp_path, pv, width=120, height=60, cell_px=16)
    assert [p.name for p in paths] == ["pixel_velocity_2022-06.tif", "pixel_velocity_2022-07.tif"]
    with rasterio.open(paths[1]) as ds:  # GDAL reads it
        assert ds.crs is None and (ds.width, ds.height) == (8, 4) and ds.count == 4
        assert tuple(ds.transform)[:6] == (16.0, 0.0, -0.5, 0.0, 16.0, -0.5)  # y down
        b = ds.read()
        assert ds.tags()["units"] == "px/day"
    row, col = ds.index(100.5, 30.0)  # the second interval's start
    assert (row, col) == (int((30 + 0.5) // 16), int((100.5 + 0.5) // 16)) == (1, 6)
    np.testing.assert_allclose(b[0, row, col], np.hypot(0.5, 20.0) / 7.0, rtol=1e-6)
    np.testing.assert_allclose(b[2, row, col], -20.0 / 7.0, rtol=1e-6)
    assert b[3, row, col] == 1 and b[3, 3, 6] == 1  # the first interval touches July
    assert b[0, 1, 0] == 0.0 and b[3, 1, 0] == 2 and np.isnan(b[0, 3, 3])  # still / empty


def _texture(w=200, h=120, seed=0):
    rng = np.random.default_rng(seed)
    n = cv2.GaussianBlur(rng.normal(size=(h + 20, w + 20)).astype(np.float32), (0, 0), 2.0)
    return np.clip(128 + 40 * (n - n.mean()) / n.std(), 0, 255).astype(np.float32)


def test_relabelled_cached_rows_equal_tracking_with_the_new_zones(tmp_path):
    """The zones are applied after tracking: a batch tracked with one set of stable points and
    relabelled with another equals the batch tracked with the other set."""
    base = _texture()
    paths = []
    for s in range(5):  # the whole view jitters by (0.3 s, -0.2 s) px
        M = np.float32([[1, 0, 0.3 * s], [0, 1, -0.2 * s]])
        img = cv2.warpAffine(base, M, (base.shape[1], base.shape[0]), flags=cv2.INTER_CUBIC)
        paths.append(tmp_path / f"f{s}.png")
        cv2.imwrite(str(paths[-1]), np.clip(np.rint(img[10:130, 10:210]), 0, 255).astype(np.uint8))
    gx, gy = np.meshgrid(np.linspace(30, 170, 8), np.linspace(30, 90, 4))
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    frames = pd.DataFrame(
        {"frame": np.arange(5), "time": pd.date_range("2022-06-06", periods=5, freq="7D", tz=TZ)}
    )

    def job(stable):
        zone = np.where(stable, "stable", "moving").astype(object)
        return TrackBatch(
            index=0,
            paths=paths,
            frames=frames,
            H=np.repeat(np.eye(3)[None], 5, 0),
            h_ok=np.ones(5, bool),
            groups=[("grid", [""] * len(grid), grid)],
            grid_zone=zone,
            stable=stable,
            method="klt",
        )

    a = np.arange(len(grid)) < 12
    b = np.arange(len(grid)) % 3 == 0
    rows_a, rows_b = track_batch(job(a)), track_batch(job(b))
    assert np.abs(rows_a["shift_x"]).max() > 0.5  # the jitter was corrected
    got = relabel_rows(rows_a, job(b).grid_zone, b, job(b))
    for c in ("x", "y", "shift_x", "shift_y"):
        np.testing.assert_allclose(got[c], rows_b[c], atol=1e-9)
    assert (got["image_zone"].astype(str) == rows_b["image_zone"].astype(str)).all()
    off = np.zeros(len(grid), bool)
    none = relabel_rows(rows_a, np.full(len(grid), "unassigned", object), off, job(off))
    np.testing.assert_allclose(none["x"], rows_a["x"] + rows_a["shift_x"], atol=1e-12)

    # with a "stable" group (queries inside the stable polygons) the refit uses it as well
    extra = np.column_stack([np.linspace(40, 160, 6), np.full(6, 60.0)])

    def job_extra(stable):
        j = job(stable)
        j.groups.append(("stable", [""] * len(extra), extra))
        return j

    none_grid = np.zeros(len(grid), bool)
    rows_c, rows_d = track_batch(job_extra(a)), track_batch(job_extra(none_grid))
    assert np.abs(rows_d["shift_x"]).max() > 0.5  # the stable group alone corrects it
    got = relabel_rows(rows_c, job(none_grid).grid_zone, none_grid, job_extra(none_grid))
    for c in ("x", "y", "shift_x", "shift_y"):
        np.testing.assert_allclose(got[c], rows_d[c], atol=1e-9)


def test_config_without_pointcloud_is_image_plane(tmp_path):
    (tmp_path / "project.toml").write_text('[project]\nname = "p"\n')  # not even a camera
    p = load_project(tmp_path / "project.toml", check_files=False)
    assert p.image_plane
    (tmp_path / "project.toml").write_text(
        '[camera]\nposition = [0, 0, 0]\nfocal_px = 9\n[pointcloud]\ncolour = "rgb"\n'
    )
    with pytest.raises(ConfigError, match=r"pointcloud.path.*leave out \[pointcloud\]"):
        load_project(tmp_path / "project.toml", check_files=False)


def _true_px_per_day(scene: Path, pv: pd.DataFrame, t3: pd.DataFrame):
    """(true px/day, true speed m/day) of the grid intervals of ``pv``: the true 3D velocity
    at the interval start (3D position from ``t3``) projected by the true camera."""
    from timelapse_velocity.camera import Camera
    from timelapse_velocity.sample.scene import true_velocity_at

    cam = Camera.load_json(scene / "truth" / "camera.json")
    pos = t3[["track_id", "time", "E", "N", "H", "valid"]].rename(
        columns={"time": "t_start", "valid": "valid3d"}
    )
    m = pv[pv["kind"] == "grid"].merge(pos, on=["track_id", "t_start"], how="inner")
    m = m[m["valid3d"] & np.isfinite(m["E"])]
    X = m[["E", "N", "H"]].to_numpy(float)
    v = true_velocity_at(scene, X[:, 0], X[:, 1])
    dt = m["dt_days"].to_numpy()
    p0, _ = cam.project(X)
    p1, _ = cam.project(X + v * dt[:, None])
    return m, np.linalg.norm(p1 - p0, axis=1) / dt, np.linalg.norm(v, axis=1)


@pytest.mark.slow
def test_sample_without_then_with_its_point_cloud(tmp_path):
    """Measured (2 batches, KLT): moving-zone median image velocity +1.3 % vs the truth
    projected to pixels (0.342 vs 0.338 px/day, median |error| 0.029 px/day); with the
    cloud added, no batch is tracked again and the moving-zone median velocity is -1.5 %
    vs truth (a run with the cloud from the start: -1.8 %)."""
    if not (SAMPLE / "project.toml").is_file():
        pytest.skip("sample_data/ is missing")
    from timelapse_velocity.checks import check_project
    from timelapse_velocity.pipeline import run, run_summary
    from timelapse_velocity.sample.demo import compare_with_truth

    scene = tmp_path / "scene"
    shutil.copytree(SAMPLE, scene, ignore=shutil.ignore_patterns("out"))
    full_toml = (scene / "project.toml").read_text()
    section = '[pointcloud]\npath = "uav_2022.laz"\ncolour = "rgb"\n'
    assert section in full_toml
    (scene / "project.toml").write_text(full_toml.replace(section, ""))
    rep = check_project(scene / "project.toml")
    assert not rep.errors and any("image coordinates only" in ln for ln in rep.lines)

    project = load_project(scene / "project.toml")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run(project)
    out, work = project.output_dir, project.work_dir
    summary = run_summary(project)
    assert summary["register"]["image_plane"] and summary["track"]["n_batches_computed"] == 2
    assert not (work / "camera.json").exists() and not (work / "tracks3d.parquet").exists()
    pv = pd.read_parquet(out / "pixel_velocities.parquet")
    csv = pd.read_csv(out / "pixel_velocities.csv")
    assert len(csv) == len(pv) > 30_000 and "v_px_per_day" in csv
    rasters = sorted((out / "rasters_image").glob("pixel_velocity_*.tif"))
    assert [p.stem[-7:] for p in rasters] == ["2022-06", "2022-07", "2022-08", "2022-09", "2022-10"]
    with rasterio.open(rasters[1]) as ds:
        band = ds.read(1)
        assert ds.crs is None and ds.transform.e > 0 and np.isfinite(band).sum() > 500
    for f in ("figures/pixel_velocity_map.png", "figures/tracks_quicklook.png", "report.md"):
        assert (out / f).stat().st_size > 1000
    assert "image plane" in (out / "report.md").read_text()
    batches = {p.name: p.stat().st_mtime_ns for p in (work / "batches").glob("*.parquet")}
    assert len(batches) == 2

    # the point cloud is added: the tracks are reused, only the survey points are tracked
    (scene / "project.toml").write_text(full_toml)
    project = load_project(scene / "project.toml")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run(project)
    track = run_summary(project)["track"]
    assert track["n_batches_computed"] == 0 and track["n_batches_reused"] == 2
    assert track["n_placed_parts_computed"] == 2 and track["n_survey_points"] == 8
    after = {p.name: p.stat().st_mtime_ns for p in (work / "batches").glob("*.parquet")}
    assert {k: after[k] for k in batches} == batches  # the same files, not rewritten
    t3 = pd.read_parquet(work / "tracks3d.parquet")
    m, true_px, speed = _true_px_per_day(scene, pv, t3)
    moving = speed > 0.05
    assert moving.sum() > 5000
    med, med_true = np.median(m["v_px_per_day"][moving]), np.median(true_px[moving])
    assert abs(med / med_true - 1) < 0.05  # measured +1.3 %
    assert np.median(np.abs(m["v_px_per_day"][moving] - true_px[moving])) < 0.05  # 0.029
    c = compare_with_truth(scene, out)
    assert abs(c["median_error_pct"]) < 5.0  # measured -1.5 %
    assert json.loads((work / "image_plane.json").read_text())["note"]
