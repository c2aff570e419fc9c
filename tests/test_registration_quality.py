"""Registration judged by the image: unseen scenes of other cameras and ranges, and cameras
that must be refused or warned about.

Each scene is a textured height-field slope seen by a pinhole camera of another focal length,
range, pitch, principal point and distortion than the scenes the registration was tuned on;
the 'real' image is rendered from a 4x denser cloud with another gain and noise. The test
asserts what back-projection needs: the visible cloud projected by the registered camera
lands within 0.5 px (median) and 1.5 px (90th percentile) of its projection by the true
camera, the quality report (held-out error, coverage, sigmas, iteration history) is filled,
and a camera is either good, or refused / warned about - never silently wrong.
"""

from __future__ import annotations

import numpy as np
import pytest
from resection_scenes import perturbed_camera  # tests/ is on sys.path

cv2 = pytest.importorskip("cv2")

from timelapse_velocity.camera import Camera  # noqa: E402
from timelapse_velocity.camera_fit import heldout_errors, parameter_sigmas  # noqa: E402
from timelapse_velocity.errors import RegistrationError  # noqa: E402
from timelapse_velocity.registration import register_camera  # noqa: E402
from timelapse_velocity.registration_options import RegistrationOptions  # noqa: E402
from timelapse_velocity.registration_quality import (  # noqa: E402
    best_iteration,
    image_change_px,
    match_coverage,
    match_depth,
)

W, H = 480, 360
E0, N0, H0 = 2600000.0, 1200000.0, 2500.0


def _noise(shape, rng, scales):
    out = np.zeros(shape, np.float32)
    for s, a in scales:
        g = rng.normal(size=(shape[0] // s + 2, shape[1] // s + 2)).astype(np.float32)
        out += a * cv2.resize(g, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return out


def make_slope_scene(
    seed: int,
    focal_px: float,
    range_m: float,
    pitch_deg: float,
    pp_offset=(0.0, 0.0),
    k1: float = 0.0,
    spacing_m: float = 0.5,
):
    """(cloud, true camera, real image) of a textured slope ``range_m`` ahead of a camera
    looking north with ``pitch_deg`` (negative: down)."""
    from scipy.ndimage import map_coordinates

    from timelapse_velocity.pointcloud import PointCloud
    from timelapse_velocity.render import render

    rng = np.random.default_rng(seed)
    p = np.radians(pitch_deg)
    cy_m, cz_m = range_m * np.cos(p), H0 + range_m * np.sin(p)  # where the view axis lands
    half = 0.75 * range_m * W / focal_px
    xs = np.arange(-half, half, spacing_m)
    ys = np.arange(cy_m - 0.8 * half, cy_m + 1.2 * half, spacing_m)
    X, Y = np.meshgrid(xs, ys)
    Z = cz_m + 0.35 * (Y - cy_m) + _noise(X.shape, rng, [(80, 6.0), (20, 1.0)])
    g = np.clip(128 + _noise(X.shape, rng, [(3, 25.0), (8, 30.0), (30, 40.0)]), 0, 255)

    def cloud_at(xq, yq):
        rc = np.vstack([(yq.ravel() - ys[0]) / spacing_m, (xq.ravel() - xs[0]) / spacing_m])
        z = map_coordinates(Z, rc, order=1, mode="nearest")
        a = map_coordinates(g, rc, order=1, mode="nearest")
        rgb = np.stack([a, a * 0.9 + 10, a * 0.8 + 20], -1).astype(np.uint8)
        return PointCloud(np.column_stack([xq.ravel() + E0, yq.ravel() + N0, z]), rgb)

    cloud = cloud_at(X, Y)
    fine = spacing_m / 2
    dense = cloud_at(*np.meshgrid(np.arange(xs[0], xs[-1], fine), np.arange(ys[0], ys[-1], fine)))
    truth = Camera.from_pose(
        W,
        H,
        [E0, N0, H0],
        1.5,
        pitch_deg,
        0.4,
        focal_px,
        cx=(W - 1) / 2 + pp_offset[0],
        cy=(H - 1) / 2 + pp_offset[1],
        dist=[k1, 0.0, 0.0, 0.0, 0.0],
    )
    real = render(dense, truth).image.astype(np.float32)
    real = np.clip(
        1.1 * real + np.random.default_rng(seed + 50).normal(0, 4, real.shape) - 5, 0, 255
    ).astype(np.uint8)
    return cloud, truth, real


def truth_error_px(cam: Camera, truth: Camera, rendering) -> np.ndarray:
    """Image distance (px) between the projections by ``cam`` and ``truth`` of the visible
    cloud (the rendered pixels' XYZ), over the points inside the true image."""
    xyz = np.asarray(rendering.xyz)[np.asarray(rendering.valid, bool)].astype(float)
    pt, _ = truth.project(xyz)
    pc, _ = cam.project(xyz)
    inside = truth.in_image(pt)
    return np.linalg.norm(pt - pc, axis=1)[inside]


# seeds, cameras and ranges the registration was not tuned on
SCENES = [
    dict(seed=101, focal_px=600.0, range_m=220.0, pitch_deg=-14.0),
    dict(seed=202, focal_px=1100.0, range_m=650.0, pitch_deg=-8.0, pp_offset=(6.0, -4.0)),
    dict(seed=303, focal_px=1600.0, range_m=1100.0, pitch_deg=-6.0, k1=-0.04, spacing_m=0.6),
]


@pytest.mark.slow
@pytest.mark.parametrize(
    "params", SCENES, ids=lambda p: f"f{p['focal_px']:.0f}_r{p['range_m']:.0f}"
)
def test_register_unseen_scene_reprojects_ground(params, tmp_path):
    cloud, truth, real = make_slope_scene(**params)
    approx = perturbed_camera(truth, [3.0, -2.5, 1.5], (0.8, -0.5, 0.0), 1.04)
    res = register_camera(
        real, cloud, approx, RegistrationOptions(matcher="sift"), diag_dir=tmp_path
    )
    err = truth_error_px(res.camera, truth, res.rendering)
    assert np.median(err) < 0.5 and np.percentile(err, 90) < 1.5, (
        np.median(err),
        np.percentile(err, 90),
        res.iterations[-1],
    )
    # the quality report: held-out error small, coverage, finite sigmas, history
    assert res.heldout_px["median"] < 0.5
    assert 0.3 <= res.coverage <= 1.0
    assert all(np.isfinite(v) and v >= 0 for v in res.sigmas.values())
    assert res.sigmas["rotation_deg"] < 0.2 and res.sigmas["centre_m"] < 5.0
    assert res.converged and not res.warnings
    assert 1 <= res.best_iteration <= len(res.iterations) <= 8
    last = res.iterations[-1]
    assert last["image_change_median_px"] < 0.1 and last["image_change_p95_px"] < 0.3
    assert (tmp_path / "registration_residuals.png").stat().st_size > 10_000


@pytest.fixture(scope="module")
def scene():
    return make_slope_scene(**SCENES[1])


@pytest.mark.slow
def test_register_corrupted_matches_refused_or_warned(scene, tmp_path):
    """A mask that leaves a small corner of the image to match: the camera is extrapolated
    over the rest; it must be refused, warned about, or good."""
    cloud, truth, real = scene
    approx = perturbed_camera(truth, [3.0, -2.5, 1.5], (0.8, -0.5, 0.0), 1.04)
    mask = np.zeros((H, W), bool)
    mask[250:, :110] = True  # ~11 % of the image
    try:
        res = register_camera(
            real,
            cloud,
            approx,
            RegistrationOptions(matcher="sift", min_inliers=12),
            mask=mask,
            diag_dir=tmp_path,
        )
    except RegistrationError as exc:
        assert "registration failed" in str(exc)
        return
    err = truth_error_px(res.camera, truth, res.rendering)
    if np.percentile(err, 90) > 1.5:
        assert res.warnings, (np.median(err), np.percentile(err, 90))
    assert res.coverage < 0.25 and any("cover only" in w for w in res.warnings)


@pytest.mark.slow
def test_register_wrong_approximate_pose_refused_or_good(scene, tmp_path):
    """An approximate camera turned away by 25 deg and 30 m off: refused with a message that
    says what to change, or (if it still finds the slope) good or warned about."""
    cloud, truth, real = scene
    approx = perturbed_camera(truth, [30.0, -20.0, 8.0], (25.0, 6.0, 0.0), 0.85)
    try:
        res = register_camera(
            real, cloud, approx, RegistrationOptions(matcher="sift"), diag_dir=tmp_path
        )
    except RegistrationError as exc:
        msg = str(exc)
        assert "approximate camera" in msg and "matcher" in msg
        return
    err = truth_error_px(res.camera, truth, res.rendering)
    assert (np.median(err) < 0.5 and np.percentile(err, 90) < 1.5) or res.warnings


# ---- the quality measures on known inputs (fast) ------------------------------------------
def test_quality_measures_on_known_correspondences():
    cam = Camera.from_pose(W, H, [E0, N0, H0], 10.0, -10.0, 0.0, 700.0)
    rng = np.random.default_rng(3)
    px = np.column_stack([rng.uniform(0, W, 600), rng.uniform(0, H, 600)])
    depth = rng.uniform(300, 800, 600)
    xyz = cam.C + cam.rays(px) * depth[:, None]
    noisy = px + rng.normal(0, 0.3, px.shape)
    # a wrong camera (0.2 deg yaw) moves the image by ~ f * tan(0.2 deg) = 2.4 px
    other = Camera.from_pose(W, H, [E0, N0, H0], 10.2, -10.0, 0.0, 700.0)
    med, p95 = image_change_px(cam, other, xyz)
    assert med == pytest.approx(700 * np.tan(np.radians(0.2)), rel=0.1)
    held = heldout_errors(cam, noisy, xyz, fit_focal=True, fit_pp=False, dist_mode="none")
    assert np.isfinite(held).all()
    assert np.median(held) == pytest.approx(0.3 * np.sqrt(np.log(4)), rel=0.25)  # Rayleigh median
    sig = parameter_sigmas(cam, noisy, xyz, fit_pp=False)
    assert 0 < sig["rotation_deg"] < 0.05 and 0 < sig["focal_px"] < 2.0
    assert match_coverage(px, W, H) == 1.0
    assert match_coverage(px[px[:, 0] < W / 2], W, H) == 0.5


def test_match_depth_measures_ground_nearer_than_the_matches():
    """Matches at 600-800 m; the visible sample has 40 % of its points at 30-200 m (a
    foreground the matches do not reach): share 0.4 +- sampling; none when all is far."""
    cam = Camera.from_pose(W, H, [E0, N0, H0], 10.0, -10.0, 0.0, 700.0)
    rng = np.random.default_rng(8)
    px = np.column_stack([rng.uniform(0, W, 2000), rng.uniform(0, H, 2000)])
    matched = cam.C + cam.rays(px[:500]) * rng.uniform(600, 800, 500)[:, None]
    near = rng.random(2000) < 0.4
    d = np.where(near, rng.uniform(30, 200, 2000), rng.uniform(400, 900, 2000))
    visible = cam.C + cam.rays(px) * d[:, None]
    depth = match_depth(cam, matched, visible)
    assert depth["nearer_ground_share"] == pytest.approx(near.mean(), abs=0.01)
    assert depth["match_range_m"][0] == pytest.approx(604, abs=5)  # p2 of U(600, 800)
    assert 30 <= depth["nearest_ground_m"] <= 45
    far = match_depth(cam, matched, visible[~near])
    assert far["nearer_ground_share"] == 0.0


def test_best_iteration_is_judged_on_the_last_iterations_matches():
    """An early camera that fits its own (top-half) matches well but is 2 px off on the
    lower half, where only the last iteration found matches, must not be kept; a later
    camera within 10 % of the last's score does not displace the last."""
    cam = Camera.from_pose(W, H, [E0, N0, H0], 10.0, -10.0, 0.0, 700.0)
    rng = np.random.default_rng(5)
    px = np.column_stack([rng.uniform(0, W, 800), rng.uniform(0, H, 800)])
    xyz = cam.C + cam.rays(px) * rng.uniform(300, 800, 800)[:, None]
    top = px[:, 1] < H / 2
    early = Camera.from_pose(W, H, [E0, N0, H0], 10.0, -10.0, 0.0, 700.0)
    a = 2.0 / H  # rows stretched about the top edge: 0 px off there, 1 px at mid-height,
    early.K[1, 2] += a * early.K[1, 2]  # 2 px at the bottom edge
    early.K[1, 1] *= 1.0 + a
    near = Camera.from_pose(W, H, [E0, N0, H0], 10.0005, -10.0, 0.0, 700.0)

    matched = px + rng.normal(0, 0.2, px.shape)  # the last iteration's matches (0.2 px noise)
    held = np.linalg.norm(cam.project(xyz)[0] - matched, axis=1)

    def cand(c, held=None):
        held = np.zeros(0) if held is None else held
        return {"cam": c, "info": {}, "p_in": matched, "x_in": xyz, "held": held}

    own_early = np.linalg.norm(early.project(xyz[top])[0] - px[top], axis=1)
    assert np.median(own_early) < 0.6  # it looked good on its own matches
    first, middle, last = cand(early), cand(near), cand(cam, held)
    assert best_iteration([first, middle, last]) is last
    assert first["info"]["final_matches_px"][1] > 1.5  # p95 on the final matches
    assert last["info"]["final_matches_px"][0] == pytest.approx(np.median(held))
    # an earlier camera clearly better than the last (whose held-out errors are large) wins
    bad_last = cand(early, held + 3.0)
    assert best_iteration([cand(cam), bad_last]) is not bad_last
    assert best_iteration([]) is None


def test_guided_matches_recover_a_known_shift():
    """The fine stage of coarse-to-fine matching: keypoints of image 0 found by local NCC in
    image 1 = image 0 shifted by (2.3, -1.6) px."""
    from timelapse_velocity.matching import extract_features, guided_matches_ncc

    rng = np.random.default_rng(0)
    g = cv2.GaussianBlur(rng.uniform(0, 255, (300, 400)).astype(np.float32), (0, 0), 2)
    g = np.clip(g * 3 - 250, 0, 255).astype(np.uint8)
    img0 = np.dstack([g] * 3)
    shift = np.float32([[1, 0, 2.3], [0, 1, -1.6]])
    img1 = cv2.warpAffine(img0, shift, (400, 300), flags=cv2.INTER_CUBIC)
    f0 = extract_features(img0, "sift", max_keypoints=500)
    m = guided_matches_ncc(f0, img1, radius=4)
    assert len(m) > 0.7 * len(f0)
    d = m.xy1 - m.xy0
    assert np.allclose(np.median(d, axis=0), [2.3, -1.6], atol=0.05)
    assert np.percentile(np.abs(d - [2.3, -1.6]), 90) < 0.3


def test_cell_percentile_ignores_scattered_mismatches_not_regional_error():
    from timelapse_velocity.registration_quality import cell_percentile

    rng = np.random.default_rng(4)
    px = np.column_stack([rng.uniform(0, W, 4000), rng.uniform(0, H, 4000)])
    err = np.abs(rng.normal(0, 0.3, 4000))
    bad = rng.random(4000) < 0.08  # 8 % scattered mismatches, 20-50 px off
    scattered = np.where(bad, rng.uniform(20, 50, 4000), err)
    assert np.percentile(scattered, 95) > 15  # over the points: dominated by mismatches
    assert cell_percentile(px, scattered, W, H) < 0.6
    regional = np.where(px[:, 0] > 0.8 * W, 5.0 + err, err)  # the right fifth is 5 px off
    assert cell_percentile(px, regional, W, H) > 4.5


def test_camera_quality_in_report(tmp_path):
    """camera.json's quality keys -> the report's 'Camera quality' section (md and html)."""
    from timelapse_velocity.export.report import camera_quality_summary, write_report

    meta = {
        "heldout_px": {"median": 0.18, "p95": 0.66},
        "coverage": 0.67,
        "sigmas": {
            "rotation_deg": 0.024,
            "centre_m": 0.028,
            "focal_px": 0.13,
            "principal_point_px": None,
        },
        "iterations": [{"k": 1}, {"k": 2}],
        "best_iteration": 2,
        "converged": True,
        "warnings": ["held-out reprojection error median 0.79 px > 0.5 px"],
        "residual_figure": "figures/registration/registration_residuals.png",
    }
    q = camera_quality_summary(meta)
    assert q["held-out reprojection median / p95 (px)"] == "0.18 / 0.66"
    assert q["sigma rotation (deg), centre (m), focal (px), principal point (px)"].endswith("n/a")
    assert q["iterations (kept)"] == "2 (2)" and q["warnings"] == meta["warnings"]
    assert q["matches added by the fallback matcher"] == "none"
    assert q["near-ground matches (reduced images)"] == "none"
    meta["iterations"] = [{"k": 1, "fallback_matches": 0}, {"k": 2, "fallback_matches": 159}]
    meta["iterations"].append({"k": 3, "fallback_matches": 164, "near_ground_matches": 1765})
    q3 = camera_quality_summary(meta)
    assert q3["matches added by the fallback matcher"] == "159 in iteration 2, 164 in 3"
    assert q3["near-ground matches (reduced images)"] == "1765 in iteration 3"
    assert camera_quality_summary({"rmse_px": 0.3}) == {}  # camera.json of an older run
    write_report(tmp_path, summary={"camera_quality": q})
    md = (tmp_path / "report.md").read_text()
    assert "**Camera quality**" in md and "0.18 / 0.66" in md and "0.79 px > 0.5 px" in md
    assert "0.18 / 0.66" in (tmp_path / "report.html").read_text()


def test_coarse_pose_from_few_pairs_brings_a_far_camera_closer():
    """15 pairs (fewer than min_inliers = 30) and an approximate camera 2 deg / 10 m / 5 %
    off: the coarse pose (principal point and distortion held) must land within 0.5 deg
    of the truth, so the next rendering matches; 11 pairs give none."""
    from resection_scenes import banded_scene

    from timelapse_velocity.camera import rotation_angle_deg
    from timelapse_velocity.registration import _coarse_pose
    from timelapse_velocity.registration_options import RegistrationOptions

    truth, px, xyz, _, _ = banded_scene(7, dist=(0.0, 0.0), pp_offset=(0, 0), noise_px=0.3)
    az, pitch, roll = truth.angles
    approx = Camera.from_pose(
        truth.width,
        truth.height,
        truth.C + [10.0, -6.0, 4.0],
        az + 2.0,
        pitch - 1.5,
        roll,
        truth.focal_px * 1.05,
    )
    before = rotation_angle_deg(approx.R, truth.R)
    res = _coarse_pose(approx, px[:15], xyz[:15], RegistrationOptions())
    assert res is not None and res.n_inliers >= 12
    assert rotation_angle_deg(res.camera.R, truth.R) < min(0.5, 0.25 * before)
    assert _coarse_pose(approx, px[:11], xyz[:11], RegistrationOptions()) is None


def test_convergence_needs_a_measured_heldout_error():
    """Converged: a fine iteration whose image change is below the thresholds or half the
    held-out error; never when the held-out error could not be measured (inf)."""
    from timelapse_velocity.registration_quality import is_converged

    o = RegistrationOptions()  # 0.1 / 0.3 px
    assert is_converged((0.05, 0.2), (0.1, 0.3), o, True)
    assert not is_converged((0.05, 0.2), (0.1, 0.3), o, False)  # not a fine iteration
    assert not is_converged((0.5, 0.2), (0.1, 0.3), o, True)  # still moving
    assert is_converged((0.5, 1.0), (1.2, 2.4), o, True)  # below half the held-out error
    assert not is_converged((0.7, 1.0), (1.2, 2.4), o, True)
    inf = float("inf")
    assert not is_converged((0.0, 0.0), (inf, inf), o, True)  # folds could not be fitted
    assert not is_converged((0.0, 0.0), (0.1, inf), o, True)
