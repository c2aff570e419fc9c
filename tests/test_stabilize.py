"""Stabilisation: homographies against a known warp, failure reporting."""

import cv2
import numpy as np
import pytest
from conftest import REAL as REAL_DATA  # tests/ is on sys.path

from timelapse_velocity.errors import InputError
from timelapse_velocity.stabilize import (
    apply_homography,
    estimate_homographies,
    homography_from_row,
)

W, H = 320, 240


def texture(width=W, height=H, seed=0, sigma=2.0):
    """Smoothed Gaussian noise, mean 128, std 40 grey levels -> (H, W) float32."""
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.normal(size=(height, width)).astype(np.float32), (0, 0), sigma)
    noise = (noise - noise.mean()) / noise.std()
    return np.clip(128 + 40 * noise, 0, 255).astype(np.float32)


def _warp(img, Hm):
    out = cv2.warpPerspective(
        img.astype(np.float32), Hm, (W, H), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT
    )
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def _true_h(angle_deg, tx, ty):
    a = np.deg2rad(angle_deg)
    c = np.array([W / 2, H / 2])
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    Hm = np.eye(3)
    Hm[:2, :2] = R
    Hm[:2, 2] = c - R @ c + [tx, ty]
    return Hm


def test_homography_recovers_known_warp_with_moving_area_masked():
    ref = texture(W, H, seed=3).astype(np.uint8)
    # frame = reference warped by G (frame px = G(ref px)); a patch of it "moves" besides
    G = _true_h(0.4, 1.7, -0.9)
    frame = _warp(ref, G)
    frame[60:140, 100:200] = np.roll(frame[60:140, 100:200], 5, axis=1)  # moving zone
    mask = np.ones((H, W), bool)
    mask[50:150, 90:210] = False
    frames = [ref, frame, np.full((H, W), 128, np.uint8)]  # frame 2: featureless
    df = estimate_homographies(lambda i: frames[i], 3, 0, mask=mask)
    assert list(df["ok"]) == [True, True, False]
    assert "only" in df.loc[2, "reason"] and np.isnan(df.loc[2, "h00"])
    assert df.loc[1, "method"] == "sift+klt"  # coarse SIFT, LK refined
    np.testing.assert_allclose(homography_from_row(df.iloc[0]), np.eye(3))
    Hest = homography_from_row(df.iloc[1])  # frame px -> ref px
    ref_pts = np.random.default_rng(1).uniform([20, 20], [W - 20, H - 20], (200, 2))
    frame_pts = apply_homography(G, ref_pts)
    err = np.linalg.norm(apply_homography(Hest, frame_pts) - ref_pts, axis=1)
    assert err.max() <= 0.2
    assert df.loc[1, "rmse_px"] <= 0.5 and df.loc[1, "n_inliers"] >= 30


def test_apply_homography_roundtrip_and_nan():
    Hm = _true_h(1.0, 3.0, -2.0)
    Hm[2, :2] = [1e-5, -2e-5]
    xy = np.array([[10.0, 20.0], [300.0, 200.0], [np.nan, 1.0]])
    back = apply_homography(np.linalg.inv(Hm), apply_homography(Hm, xy))
    np.testing.assert_allclose(back[:2], xy[:2], atol=1e-9)
    assert np.isnan(back[2]).all()


def test_bad_ref_index_and_mask():
    img = texture(W, H).astype(np.uint8)
    with pytest.raises(InputError):
        estimate_homographies(lambda i: img, 2, 5)
    with pytest.raises(InputError):
        estimate_homographies(lambda i: img, 2, 0, mask=np.ones((5, 5), bool))


def test_klt_fallback_when_descriptor_matching_fails():
    ref = texture(W, H, seed=4).astype(np.uint8)
    G = _true_h(-0.3, -2.2, 1.4)
    frame = _warp(ref, G)
    frame = np.clip(0.5 * frame.astype(np.float32) + 70, 0, 255).astype(np.uint8)  # exposure change
    frames = [ref, frame]
    # ratio=0 rejects every SIFT match, so the Lucas-Kanade grid has to do the work
    df = estimate_homographies(lambda i: frames[i], 2, 0, ratio=0.0)
    assert df.loc[1, "ok"] and df.loc[1, "method"] == "klt"  # coarse LK + LK refine
    assert "coarse sift: 0 inliers" in df.loc[1, "reason"]
    ref_pts = np.random.default_rng(2).uniform([20, 20], [W - 20, H - 20], (200, 2))
    err = np.linalg.norm(
        apply_homography(homography_from_row(df.iloc[1]), apply_homography(G, ref_pts)) - ref_pts,
        axis=1,
    )
    assert err.max() <= 0.2
    off = estimate_homographies(lambda i: frames[i], 2, 0, ratio=0.0, klt_fallback=False)
    assert not off.loc[1, "ok"] and np.isnan(off.loc[1, "h00"])


@pytest.mark.slow
@pytest.mark.real
def test_real_frames_stabilised_and_fog_rejected():

    from timelapse_velocity.tracking import default_mask

    images = REAL_DATA / "images"
    if not images.exists():
        pytest.skip(f"real data absent: {images}")
    files = sorted(images.glob("*.jpg"))
    chosen = [files[0], files[1], files[16], files[17]]  # 16: fog; 17: hard shadows and snow
    load = lambda i: cv2.imread(str(chosen[i]), cv2.IMREAD_GRAYSCALE)  # noqa: E731
    df = estimate_homographies(load, len(chosen), 0, mask=default_mask(load(0)))
    print(df[["frame", "n_inliers", "rmse_px", "method", "ok", "reason"]].to_string())
    assert list(df["ok"]) == [True, True, False, True]
    assert (df.loc[df["ok"], "rmse_px"] <= 1.0).all()
