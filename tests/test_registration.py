"""Resection from 2D-3D sets and the render-match-resect registration loop."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from conftest import REAL as REAL_DATA  # tests/ is on sys.path
from resection_scenes import perturbed_camera  # tests/ is on sys.path

cv2 = pytest.importorskip("cv2")

from timelapse_velocity.camera import Camera, rotation_angle_deg  # noqa: E402
from timelapse_velocity.errors import RegistrationError  # noqa: E402
from timelapse_velocity.registration import (  # noqa: E402
    _geometric_filter,
    assign_points,
    register_camera,
)
from timelapse_velocity.registration_options import RegistrationOptions  # noqa: E402
from timelapse_velocity.resection import resect  # noqa: E402

REAL = REAL_DATA

TRUE_CAM = dict(
    width=2048,
    height=1536,
    position=[2600000.0, 1100000.0, 2500.0],
    azimuth_deg=45.0,
    pitch_deg=-10.0,
    roll_deg=1.0,
    focal_px=1500.0,
)


def synthetic_set(n=800, outliers=0.15, noise_px=0.3, dist=None, seed=1):
    """Points 50-400 m in front of a known camera; (camera, px, xyz, outlier mask)."""
    rng = np.random.default_rng(seed)
    cam = Camera.from_pose(**TRUE_CAM, cx=1030.0, cy=760.0, dist=dist)
    uv = np.column_stack([rng.uniform(0, 2047, n), rng.uniform(0, 1535, n)])
    xyz = cam.C + cam.rays(uv) * rng.uniform(50, 400, n)[:, None]
    px, _ = cam.project(xyz)
    px += rng.normal(0, noise_px, px.shape)
    out = rng.random(n) < outliers
    px[out] = rng.uniform(0, 2000, (out.sum(), 2))
    return cam, px, xyz, out


def image_space_error(cam_a: Camera, cam_b: Camera, rendering, step=25) -> np.ndarray:
    """(K,) px distance between the projections by two cameras of rendered terrain points."""
    X = rendering.xyz[rendering.valid][::step]
    return np.linalg.norm(cam_a.project(X)[0] - cam_b.project(X)[0], axis=1)


def assert_camera_close(got: Camera, truth: Camera, centre_m, rot_deg, focal_rel):
    assert np.linalg.norm(got.C - truth.C) < centre_m
    assert rotation_angle_deg(got.R, truth.R) < rot_deg
    assert abs(got.focal_px / truth.focal_px - 1) < focal_rel


@pytest.mark.parametrize("start", ["dlt", "approx"])
def test_resect_recovers_camera_with_outliers(start):
    cam, px, xyz, out = synthetic_set()
    approx = None
    if start == "approx":
        approx = Camera.from_pose(2048, 1536, cam.C + [3.0, -2.0, 2.0], 46.0, -9.0, 0.0, 1400.0)
    res = resect(px, xyz, approx, width=2048, height=1536)
    assert_camera_close(res.camera, cam, 0.05, 0.01, 0.002)
    assert np.mean(res.inliers == ~out) > 0.99
    assert res.rmse_px < 0.3 * np.sqrt(2) * 1.15  # noise is 0.3 px per axis
    assert np.abs(res.camera.K[:2, 2] - [1030, 760]).max() < 2.0


def test_resect_fits_distortion_only_when_asked_and_covered():
    dist = [-0.08, 0.02, 0, 0, 0]
    cam, px, xyz, out = synthetic_set(outliers=0.05, dist=dist)
    auto = resect(px, xyz, None, width=2048, height=1536, distortion="auto")
    assert auto.distortion_fitted
    assert abs(auto.camera.dist[0] - dist[0]) < 0.005
    assert_camera_close(auto.camera, cam, 0.1, 0.02, 0.003)
    none = resect(px, xyz, None, width=2048, height=1536, distortion="none")
    assert not none.distortion_fitted and not np.any(none.camera.dist)
    assert none.rmse_px > 2 * auto.rmse_px
    # points in one image quarter only: "auto" must not fit distortion; it keeps the start
    # camera's k1, k2 (zero when it has none)
    quarter = (px[:, 0] < 1024) & (px[:, 1] < 768)
    part = resect(px[quarter], xyz[quarter], cam, distortion="auto")
    assert not part.distortion_fitted and np.allclose(part.camera.dist, cam.dist)
    start = cam.copy()
    start.dist[:] = 0.0
    part = resect(px[quarter], xyz[quarter], start, distortion="auto")
    assert not part.distortion_fitted and not np.any(part.camera.dist)


def test_resect_too_few_points_raises():
    cam, px, xyz, _ = synthetic_set(n=5, outliers=0.0)
    with pytest.raises(RegistrationError, match="at least"):
        resect(px, xyz, None, width=2048, height=1536)


def test_geometric_filter_handles_identical_views():
    """Near convergence real and synthetic views coincide: the F test degenerates, H must not."""
    rng = np.random.default_rng(0)
    xy0 = rng.uniform(0, 640, (500, 2))
    xy1 = xy0 + rng.normal(0, 0.3, xy0.shape)
    bad = rng.random(500) < 0.2
    xy1[bad] += rng.uniform(20, 80, (bad.sum(), 2))
    keep = _geometric_filter(xy0, xy1, thr=2.0)
    assert np.mean(keep == ~bad) > 0.98


class _FakeRendering:
    def __init__(self, cam):
        H, W = cam.height, cam.width
        yy, xx = np.mgrid[0:H, 0:W]
        px = np.column_stack([xx.ravel(), yy.ravel()]).astype(float)
        xyz = cam.C + cam.rays(px) * 100.0
        self.xyz = xyz.reshape(H, W, 3)
        self.range_m = np.full((H, W), 100.0, np.float32)
        self.valid = np.ones((H, W), bool)
        self.valid[:, :20] = False
        self.xyz[~self.valid] = np.nan


def test_assign_points_takes_nearest_valid_pixel():
    cam = Camera.from_pose(80, 60, [0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 70.0)
    r = _FakeRendering(cam)
    xy = np.array([[30.3, 20.6], [18.4, 10.0], [5.0, 5.0]])
    xyz, offset = assign_points(r, cam, xy, max_assign_px=2.5)
    assert np.allclose(cam.project(xyz[:1])[0], [[30, 21]], atol=1e-6)
    assert np.allclose(offset[0], [0.3, -0.4], atol=1e-6)
    assert np.allclose(cam.project(xyz[1:2])[0], [[20, 10]], atol=1e-6)  # 1.6 px away
    assert np.all(np.isnan(xyz[2]))  # 15 px from any geometry


@pytest.mark.real
def test_resect_real_grabengufer_frame1():
    grid = REAL / "authors_pips_tracks" / "m220606170502705_raw_points1.txt"
    pts3d = REAL / "authors_3d" / "tracked_coordinates_1.txt"
    if not (grid.is_file() and pts3d.is_file()):
        pytest.skip(f"real data not found under {REAL}")
    px_all = np.loadtxt(grid)
    tab = np.loadtxt(pts3d, skiprows=1)
    ids = tab[:, 0].astype(int)
    res = resect(px_all[ids], tab[:, 1:4], None, width=2048, height=1536, ransac_px=2.0)
    c = res.camera
    assert np.linalg.norm(c.C - [2628621.7, 1104518.2, 2799.2]) < 2.0
    assert abs(c.focal_px / 1300.0 - 1) < 0.03
    assert res.rmse_px <= 1.0
    assert 0.75 < res.inliers.mean() < 0.95  # README: ~85 % agree within 2 px


# ---- the full loop on a small synthetic scene -----------------------------------------------
def _noise_raster(shape, rng, scales):
    out = np.zeros(shape, np.float32)
    for s, a in scales:
        g = rng.normal(size=(shape[0] // s + 2, shape[1] // s + 2)).astype(np.float32)
        out += a * cv2.resize(g, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return out


@pytest.fixture(scope="module")
def scene():
    return make_test_scene()


def make_test_scene():
    """Textured height field (0.5 m grid, LV95-sized coordinates) + true camera + 'real' image.

    The 'real' image is rendered from a 4x denser cloud of the same surface (bilinear in the
    height and albedo rasters), with another gain and noise, so that it does not share the
    block artefacts of the 0.5 m cloud's rendering (shared artefacts lock matches to zero
    displacement and stall the loop, which a photograph never does).
    """
    from scipy.ndimage import map_coordinates

    from timelapse_velocity.pointcloud import PointCloud
    from timelapse_velocity.render import render

    rng = np.random.default_rng(0)
    E0, N0, H0 = 2600000.0, 1200000.0, 2000.0
    xs, ys = np.arange(-160, 160, 0.5), np.arange(60, 420, 0.5)
    X, Y = np.meshgrid(xs, ys)
    Z = 1880 + 0.25 * (Y - 60) + _noise_raster(X.shape, rng, [(40, 4.0), (10, 0.7)])
    g = np.clip(128 + _noise_raster(X.shape, rng, [(2, 25.0), (6, 30.0), (20, 40.0)]), 0, 255)

    def cloud_at(xq, yq):
        rc = np.vstack([(yq.ravel() - ys[0]) / 0.5, (xq.ravel() - xs[0]) / 0.5])
        z = map_coordinates(Z, rc, order=1, mode="nearest")
        a = map_coordinates(g, rc, order=1, mode="nearest")
        rgb = np.stack([a, a * 0.9 + 10, a * 0.8 + 20], -1).astype(np.uint8)
        return PointCloud(np.column_stack([xq.ravel() + E0, yq.ravel() + N0, z]), rgb)

    cloud = cloud_at(X, Y)
    dense = cloud_at(*np.meshgrid(np.arange(-160, 159.5, 0.25), np.arange(60, 419.5, 0.25)))
    cam = Camera.from_pose(480, 360, [E0, N0, H0], 2.0, -22.0, 0.5, 420.0)
    real = render(dense, cam).image.astype(np.float32)
    noise = np.random.default_rng(5).normal(0, 4, real.shape)
    real = np.clip(1.1 * real + noise - 5, 0, 255).astype(np.uint8)  # other gain + noise
    return cloud, cam, real


@pytest.mark.slow
def test_register_camera_recovers_perturbed_camera(scene, tmp_path):
    cloud, cam, real = scene
    approx = perturbed_camera(cam, [2.0, -1.5, 1.0], (0.6, -0.4, 0.3), 1.04)
    res = register_camera(
        real, cloud, approx, RegistrationOptions(matcher="sift"), diag_dir=tmp_path
    )
    # principal point and pitch trade in this small view: the rotation is as good as its
    # sigma from the Jacobian says (~0.07 deg), while the image agrees to ~0.01 px
    rot_tol = max(0.05, 3 * res.sigmas["rotation_deg"])
    assert res.sigmas["rotation_deg"] < 0.2
    assert_camera_close(res.camera, cam, 1.0, rot_tol, 0.01)
    assert res.rmse_px <= 1.5
    assert np.median(image_space_error(res.camera, cam, res.rendering)) < 0.3
    assert res.n_inliers >= 500 and res.n_matches >= res.n_inliers
    assert 1 <= len(res.iterations) <= 3 + 5  # iterations + max_extra_iterations
    assert res.converged
    assert {
        "matches",
        "inliers",
        "rmse_px",
        "centre_change_m",
        "rotation_change_deg",
        "focal_change_rel",
        "k",
        "heldout_median_px",
        "heldout_p95_px",
        "image_change_median_px",
        "image_change_p95_px",
        "seconds",
    } <= set(res.iterations[0])
    last = res.iterations[-1]
    assert last["image_change_median_px"] < 0.1 and last["image_change_p95_px"] < 0.3
    assert res.heldout_px["median"] < 0.5 and res.heldout_px["p95"] < 1.5
    assert not res.warnings
    assert res.rendering.valid.shape == (360, 480)
    assert (tmp_path / "registration_matches.png").stat().st_size > 10_000
    assert (tmp_path / "registration_residuals.png").is_file()


@pytest.mark.slow
def test_register_camera_bad_start_converges_or_raises(scene, tmp_path):
    cloud, cam, real = scene
    starts = [
        perturbed_camera(cam, [20.0, -20.0, 5.0], (12.0, 4.0, 2.0), 1.2),
        perturbed_camera(cam, [0.0, 0.0, 0.0], (180.0, 0.0, 0.0), 1.0),
    ]  # looking away
    outcomes = []
    for i, approx in enumerate(starts):
        try:
            res = register_camera(
                real, cloud, approx, RegistrationOptions(matcher="sift"), diag_dir=tmp_path / str(i)
            )
        except RegistrationError as exc:
            outcomes.append("error")
            assert "try a better approximate camera" in str(exc)
            continue
        outcomes.append("ok")
        # never silently wrong: the far start (12 deg, 28 m, 20 %) is beyond the issue's
        # +-5 deg / +-15 m / +-10 % range, whose bound is rotation <= 0.1 deg, centre <= 2 m
        # (this small 480x360 view leaves ~0.07 deg of pitch / principal point trade-off,
        # which the rotation sigma reports)
        assert_camera_close(res.camera, cam, 2.0, max(0.1, 3 * res.sigmas["rotation_deg"]), 0.01)
    assert outcomes[1] == "error"


@pytest.mark.slow
def test_fallback_matcher_completes_a_matcher_that_finds_nothing(scene, tmp_path, monkeypatch):
    """A matcher that leaves fewer than min_inliers usable pairs (here: none at all) gets the
    fallback matcher's (SIFT) matches added, in that iteration and every later one; the
    camera is then as good as SIFT's own. Without a fallback the registration is refused."""
    import timelapse_velocity.registration as reg
    from timelapse_velocity.matching import Matches

    cloud, cam, real = scene
    approx = perturbed_camera(cam, [2.0, -1.5, 1.0], (0.6, -0.4, 0.3), 1.04)
    real_match, real_features = reg.match_images, reg.extract_features
    calls = []

    def match_images(img0, img1, method="sift", **kw):
        calls.append(method)
        if method == "xfeat":  # a matcher that finds nothing in this scene
            return Matches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        return real_match(img0, img1, method, **kw)

    def extract_features(image, method="sift", **kw):  # no network needed for "xfeat"
        return real_features(image, "sift", **kw)

    monkeypatch.setattr(reg, "match_images", match_images)
    monkeypatch.setattr(reg, "extract_features", extract_features)
    res = register_camera(
        real, cloud, approx, RegistrationOptions(matcher="xfeat"), diag_dir=tmp_path
    )
    assert "sift" in calls and "xfeat" in calls
    assert all(it["fallback_matches"] > 100 for it in res.iterations)
    assert np.median(image_space_error(res.camera, cam, res.rendering)) < 0.3
    assert res.heldout_px["median"] < 0.5
    with pytest.raises(RegistrationError, match="min_inliers"):
        register_camera(
            real,
            cloud,
            approx,
            RegistrationOptions(matcher="xfeat", fallback_matcher="none"),
            diag_dir=tmp_path,
        )


@pytest.mark.slow
def test_refusal_after_an_early_stop_says_why_the_iterations_stopped(scene, tmp_path, monkeypatch):
    """A camera refused after the iterations ended early (a later rendering left too few
    matches) names that reason too: the refusal is of an earlier iteration's camera."""
    import timelapse_velocity.registration as reg

    cloud, cam, real = scene
    approx = perturbed_camera(cam, [2.0, -1.5, 1.0], (0.6, -0.4, 0.3), 1.04)
    done = []
    real_resect = reg.resect

    def resect_once(*args, **kwargs):
        if done:  # every fit after the first iteration fails, as with too few matches
            raise RegistrationError("only 4 correspondences (need at least 30)")
        return real_resect(*args, **kwargs)

    monkeypatch.setattr(reg, "resect", resect_once)
    # a held-out limit no camera meets: the first iteration's camera is refused
    opts = RegistrationOptions(matcher="sift", max_heldout_px=1e-6)
    with pytest.raises(RegistrationError) as err:
        register_camera(
            real, cloud, approx, opts, diag_dir=tmp_path, progress=lambda *a: done.append(a)
        )
    msg = str(err.value)
    assert "misses matches it was not fitted to" in msg and "iteration 1" in msg
    assert "the iterations stopped early: iteration 2: only 4 correspondences" in msg


@pytest.mark.slow
@pytest.mark.parametrize("matcher", ["lightglue"])
def test_register_camera_learned_matcher(scene, matcher):
    from timelapse_velocity.weights import weight_path

    try:
        weight_path("disk"), weight_path("disk_lightglue")
    except Exception as exc:
        pytest.skip(f"LightGlue weights not prepared: {exc}")
    cloud, cam, real = scene
    approx = perturbed_camera(cam, [2.0, -1.5, 1.0], (0.6, -0.4, 0.3), 1.04)
    # principal point held: with it free, pitch and c_y trade (a 0.1 deg error moves the
    # image by < 0.2 px at the border), which this small view cannot resolve
    res = register_camera(
        real,
        cloud,
        approx,
        RegistrationOptions(
            matcher=matcher, iterations=2, max_keypoints=2048, fit_principal_point=False
        ),
    )
    assert_camera_close(res.camera, cam, 1.0, 0.05, 0.01)
    assert res.rmse_px <= 1.5
    assert np.median(image_space_error(res.camera, cam, res.rendering)) < 0.3


# ---- the sample scene (sample_data/, written by timelapse_velocity.sample.scene)
# ------------------
SAMPLE = Path(os.environ.get("TLV_SAMPLE_DIR", Path(__file__).resolve().parents[1] / "sample_data"))


def _sample_reference_frame(scene: Path):
    """First frame without snow, fog or jitter (truth/frames.csv), as (H, W, 3) uint8 RGB."""
    import csv

    from PIL import Image

    with open(scene / "truth" / "frames.csv", newline="") as fh:
        for row in csv.DictReader(fh):
            if row["snow"] == "False" and float(row["fog"]) == 0 and float(row["jitter_deg"]) == 0:
                return np.asarray(Image.open(scene / "images" / row["file"]).convert("RGB"))
    pytest.skip(f"{scene}: no frame without snow / fog / jitter")


@pytest.mark.slow
def test_register_camera_on_sample_scene(tmp_path):
    """From the approximate camera of sample_data/project.toml (~4 m, ~3 deg, 5 % off).

    The scene is weakly conditioned (a band of terrain at similar range): principal point,
    pitch and centre trade against each other, so the test checks what back-projection needs,
    the image-space agreement of the registered camera with the truth over the rendered
    terrain, plus loose parameter bounds.
    """

    needed = [
        SAMPLE / "project.toml",
        SAMPLE / "uav_2022.laz",
        SAMPLE / "truth" / "camera.json",
        SAMPLE / "truth" / "frames.csv",
    ]
    if not all(p.is_file() for p in needed):
        pytest.skip(f"sample scene not found under {SAMPLE} (make sample)")
    from timelapse_velocity.pointcloud import read_pointcloud
    from timelapse_velocity.sample.metrics import approximate_camera

    truth = Camera.load_json(SAMPLE / "truth" / "camera.json")
    image = _sample_reference_frame(SAMPLE)
    approx = approximate_camera(SAMPLE)
    cloud = read_pointcloud(SAMPLE / "uav_2022.laz")
    mask = np.ones(image.shape[:2], bool)
    mask[:20] = False  # burnt-in text banner
    res = register_camera(
        image, cloud, approx, RegistrationOptions(matcher="sift"), mask=mask, diag_dir=tmp_path
    )
    err = image_space_error(truth, res.camera, res.rendering)
    assert np.median(err) < 0.6 and np.percentile(err, 90) < 1.5  # px
    assert res.rmse_px <= 1.5
    assert np.linalg.norm(res.camera.C - truth.C) < 3.0
    assert abs(res.camera.focal_px / truth.focal_px - 1) < 0.02
