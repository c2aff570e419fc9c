"""backproject(): pixels -> 3D through a rendering, against the analytic ray-plane intersection."""

from __future__ import annotations

import numpy as np
import plane_scene  # tests/ is on sys.path
import pytest
from plane_scene import E0, H0, N0, SLOPE_E, SLOPE_N, plane_camera, plane_h

from timelapse_velocity.camera import Camera
from timelapse_velocity.errors import InputError
from timelapse_velocity.georeference import COLUMNS, backproject
from timelapse_velocity.pointcloud import PointCloud
from timelapse_velocity.render import Rendering, render


def plane_cloud(spacing=0.5, seed=0):
    return plane_scene.plane_cloud(spacing, seed, rgb=False)


def ray_plane(camera, px):
    """Analytic intersection (N, 3) of the pixel rays with the plane."""
    d = camera.rays(px)
    c = camera.C
    f_c = c[2] - H0 - SLOPE_N * (c[1] - N0) - SLOPE_E * (c[0] - E0)
    t = -f_c / (d[:, 2] - SLOPE_N * d[:, 1] - SLOPE_E * d[:, 0])
    return c + t[:, None] * d


@pytest.fixture(scope="module")
def camera():
    return plane_camera()


@pytest.fixture(scope="module")
def rendering(camera):
    return render(plane_cloud(), camera)


def _interior_pixels(rendering, n, seed=0):
    """Random sub-pixel positions whose 3x3 neighbourhood is valid."""
    from scipy.ndimage import binary_erosion

    ok = binary_erosion(rendering.valid, np.ones((5, 5), bool))
    yy, xx = np.nonzero(ok)
    rng = np.random.default_rng(seed)
    i = rng.choice(len(xx), n)
    return np.column_stack([xx[i], yy[i]]) + rng.uniform(-0.5, 0.5, (n, 2))


def test_matches_analytic_ray_plane_intersection(camera, rendering):
    px = _interior_pixels(rendering, 3000)
    df = backproject(camera, rendering, px, rmse_px=0.8)
    assert list(df.columns) == COLUMNS and len(df) == 3000
    assert df["valid"].mean() > 0.97
    v = df[df["valid"]]
    truth = ray_plane(camera, px[df["valid"].to_numpy()])
    err = np.linalg.norm(v[["E", "N", "H"]].to_numpy() - truth, axis=1)
    rng_true = np.linalg.norm(truth - camera.C, axis=1)
    assert np.max(err / rng_true) < 1e-3  # within 0.1 % of range
    assert np.median(err / rng_true) < 1e-6  # exact for a planar patch (perspective-correct)
    np.testing.assert_allclose(v["range_m"], rng_true, rtol=1e-3)
    # on a plane the lookup lies on the surface (bilinear of coplanar points)
    assert np.abs(v["H"] - plane_h(v["E"], v["N"])).max() < 0.01
    assert v["reproj_px"].max() <= 2.0 and v["reproj_px"].median() < 1.5
    # sigma_m = rmse_px * range / focal_px
    np.testing.assert_allclose(v["sigma_m"], 0.8 * v["range_m"] / camera.focal_px, rtol=1e-9)


def test_sky_outside_and_nan_pixels_are_invalid(camera, rendering):
    px = np.array([[100.0, 2.0], [-5.0, 80.0], [250.0, 80.0], [np.nan, 80.0]])
    df = backproject(camera, rendering, px)
    assert not df["valid"].any()
    assert df[["E", "N", "H", "range_m", "sigma_m"]].isna().all().all()


def test_reprojection_filter_rejects_corrupted_lookups(camera, rendering):
    bad = Rendering(rendering.image, rendering.xyz.copy(), rendering.range_m, rendering.valid)
    bad.xyz[100:110, 50:60, 0] += 5.0  # 5 m east at ~150 m range: ~6 px off
    px = np.array([[55.2, 104.7], [54.0, 105.0], [150.3, 100.2]])
    df = backproject(camera, bad, px)
    assert df["valid"].tolist() == [False, False, True]
    assert (df["reproj_px"].iloc[:2] > 4.0).all()  # the reason is reported
    assert df.loc[:1, "E"].isna().all()
    # a tight threshold rejects the ordinary lookups too (their support lies ~0.5-2 px away)
    px = _interior_pixels(rendering, 500, seed=2)
    tight = backproject(camera, rendering, px, max_reprojection_px=0.05)
    loose = backproject(camera, rendering, px, max_reprojection_px=2.0)
    assert tight["valid"].mean() < 0.05 and loose["valid"].mean() > 0.97
    assert (tight.loc[tight["valid"], "reproj_px"] <= 0.05).all()
    assert (loose.loc[loose["valid"], "reproj_px"] <= 2.0).all()


def test_depth_edge_takes_one_surface_not_a_blend(camera):
    far = plane_cloud(spacing=0.5)
    ee, hh = np.meshgrid(np.arange(-6.0, 6.0, 0.05), np.arange(1080.0, 1092.0, 0.05))
    wall = np.column_stack([E0 + ee.ravel(), np.full(ee.size, N0 + 30.0), hh.ravel()])
    both = PointCloud(
        np.vstack([far.xyz, wall]), np.vstack([far.rgb, np.full((len(wall), 3), 255, np.uint8)])
    )
    r = render(both, camera)
    # pixels straddling the wall's left edge (wall at ~30 m, plane behind at >100 m)
    edge_e = E0 - 6.0
    uv, _ = camera.project(np.array([[edge_e, N0 + 30.0, h] for h in np.linspace(1082, 1090, 9)]))
    px = np.concatenate([uv + [dx, 0.0] for dx in np.linspace(-6.0, 6.0, 25)])
    df = backproject(camera, r, px)
    rng = df.loc[df["valid"], "range_m"].to_numpy()
    assert len(rng) > 40
    on_wall = (rng > 29.0) & (rng < 40.0)
    on_plane = rng > 100.0
    assert (on_wall | on_plane).all()  # never a point floating between the two
    assert on_wall.any() and on_plane.any()


def test_corners_holding_one_point_give_that_points_depth(camera):
    """A cloud sparser than the pixels puts the same point in neighbouring pixels: the
    result is the query's own ray at that point's depth (camera frame), not rounding noise
    of a singular least-squares system."""
    H, W = camera.height, camera.width
    p = camera.C + 300.0 * camera.rays(np.array([[100.0, 75.0]]))[0]
    # a 4 x 4 px block of pixels all holding p, nothing around it
    xyz = np.full((H, W, 3), np.nan)
    valid = np.zeros((H, W), bool)
    xyz[73:77, 98:102] = p
    valid[73:77, 98:102] = True
    r = Rendering(np.zeros((H, W, 3), np.uint8), xyz, np.full((H, W), 300.0, np.float32), valid)
    rng = np.random.default_rng(4)
    px = np.array([100.0, 75.0]) + rng.uniform(-0.9, 0.9, (200, 2))  # 2 x 2 inside the block
    df = backproject(camera, r, px)
    v = df["valid"].to_numpy()
    assert v.all()
    z_p = (camera.R @ (p - camera.C))[2]
    got = df[["E", "N", "H"]].to_numpy()[v]
    z = (got - camera.C) @ camera.R.T
    assert np.abs(z[:, 2] - z_p).max() < 1e-6 * z_p  # exactly p's depth
    truth = camera.C + camera.rays(px[v]) * (z_p / (camera.rays(px[v]) @ camera.R.T)[:, 2:3])
    assert np.linalg.norm(got - truth, axis=1).max() < 1e-6 * z_p  # on the query's ray


def test_nearest_fallback_near_a_hole(camera, rendering):
    holey = Rendering(
        rendering.image, rendering.xyz.copy(), rendering.range_m.copy(), rendering.valid.copy()
    )
    holey.valid[90, 100] = False
    holey.xyz[90, 100] = np.nan
    df = backproject(camera, holey, np.array([[100.2, 90.1]]))
    assert bool(df["valid"].iloc[0])
    truth = ray_plane(camera, np.array([[100.2, 90.1]]))[0]
    got = df[["E", "N", "H"]].to_numpy()[0]
    # nearest pixel centre is <= 1 px away: error <= ~1.2 px * range / f
    assert np.linalg.norm(got - truth) < 1.2 * df["range_m"].iloc[0] / camera.focal_px


def test_shape_mismatch_is_an_input_error(camera, rendering):
    other = Camera.from_pose(100, 80, camera.C, 0.0, -20.0, 0.0, focal_px=100.0)
    with pytest.raises(InputError, match="100x80"):
        backproject(other, rendering, np.zeros((1, 2)))


def test_fast_undistort_matches_camera_inverse():
    from timelapse_velocity.georeference import _undistort

    cam = Camera.from_pose(
        2048,
        1536,
        (E0, N0, 1100.0),
        0.0,
        -20.0,
        0.0,
        focal_px=1600.0,
        dist=[-0.08, 0.02, 0.001, -0.0005, 0.0],
    )
    rng = np.random.default_rng(0)
    px = np.column_stack([rng.uniform(-0.5, 2047.5, 5000), rng.uniform(-0.5, 1535.5, 5000)])
    a = _undistort(cam, px)
    b = cam.undistort_normalized(px)
    assert np.max(np.abs(a - b)) * cam.focal_px < 1e-6  # px


def test_footprint_is_the_surface_displacement_per_pixel(camera, rendering):
    """footprint_m_per_px against the analytic ray-plane intersection 1 px either side: the
    camera looks 20 deg down at a plane tilted away, so the footprint exceeds range / f."""
    from timelapse_velocity.georeference import footprint_m_per_px

    px = _interior_pixels(rendering, 300, seed=5)
    got = footprint_m_per_px(camera, rendering, px)
    d = [ray_plane(camera, px + s) for s in ([1, 0], [-1, 0], [0, 1], [0, -1])]
    gx = np.linalg.norm(d[0] - d[1], axis=1) / 2
    gy = np.linalg.norm(d[2] - d[3], axis=1) / 2
    want = np.sqrt((gx**2 + gy**2) / 2)
    facing = np.linalg.norm(ray_plane(camera, px) - camera.C, axis=1) / camera.focal_px
    assert np.median(want / facing) > 1.5  # oblique: the case the range / f rule misses
    ok = np.isfinite(got)
    assert ok.mean() > 0.95
    # measured: median ratio 1 + 6e-7, p90 |ratio - 1| 2e-6 (perspective-correct lookups)
    np.testing.assert_allclose(np.median(got[ok] / want[ok]), 1.0, atol=1e-3)
    assert np.percentile(np.abs(got[ok] / want[ok] - 1), 90) < 1e-3
