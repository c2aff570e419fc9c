"""render(): analytic tilted textured plane seen by a known camera (truth known exactly)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from plane_scene import E0, N0, plane_camera, plane_cloud, plane_h, texture  # tests/ is on sys.path

from timelapse_velocity.camera import Camera
from timelapse_velocity.errors import InputError
from timelapse_velocity.pointcloud import PointCloud
from timelapse_velocity.render import Rendering, render


@pytest.fixture(scope="module")
def camera():
    return plane_camera()


@pytest.fixture(scope="module")
def plane_rendering(camera):
    return render(plane_cloud(), camera)


def _pixel_grid(valid):
    yy, xx = np.nonzero(valid)
    return np.column_stack([xx, yy]).astype(float)


def test_rendered_points_lie_on_plane_and_reproject_to_their_pixel(camera, plane_rendering):
    r = plane_rendering
    assert r.image.shape == (150, 200, 3) and r.image.dtype == np.uint8
    assert r.xyz.shape == (150, 200, 3) and r.range_m.dtype == np.float32
    assert r.valid.mean() > 0.7  # the plane fills most of the view below the horizon
    p = r.xyz[r.valid]
    assert np.abs(p[:, 2] - plane_h(p[:, 0], p[:, 1])).max() < 0.02  # m
    uv, _ = camera.project(p)
    err = np.hypot(*(uv - _pixel_grid(r.valid)).T)
    assert np.percentile(err, 99) < 0.7 and err.max() < 0.75  # px
    # the kept point is the front-surface point nearest the pixel centre: no half-pixel bias
    # towards the near edge of each pixel (plain min-depth z-buffering gives ~0.35 px here)
    offset = (uv - _pixel_grid(r.valid)).mean(axis=0)
    assert np.abs(offset).max() < 0.15 and np.median(err) < 0.3
    # range map = distance camera -> stored point; NaN exactly where not valid
    np.testing.assert_allclose(r.range_m[r.valid], np.linalg.norm(p - camera.C, axis=1), rtol=1e-6)
    assert np.isnan(r.range_m[~r.valid]).all() and np.isnan(r.xyz[~r.valid]).all()
    # colours are those of the stored points (no filling at valid pixels)
    np.testing.assert_array_equal(r.image[r.valid], texture(p[:, 0], p[:, 1]))


def test_sky_stays_black_and_empty(camera, plane_rendering):
    r = plane_rendering
    # rays above the plane's far edge (N0 + 500 m, H = 1050 m) meet no geometry
    e = E0 + np.linspace(-310, 310, 400)
    edge, _ = camera.project(
        np.column_stack([e, np.full_like(e, N0 + 500.0), plane_h(e, N0 + 500.0)])
    )
    edge = edge[np.argsort(edge[:, 0])]
    edge_row = np.interp(np.arange(200), edge[:, 0], edge[:, 1])
    sky = np.arange(150)[:, None] < edge_row[None, :] - 1.5
    assert sky.mean() > 0.1
    assert not r.valid[sky].any()
    assert not r.filled[sky].any()
    assert (r.image[sky] == 0).all()


def test_far_points_behind_a_near_wall_are_removed(camera):
    # a sparse vertical wall 30 m in front of the camera (gaps of ~2-3 px at point_size 1)
    far = plane_cloud(spacing=0.6)
    ee, hh = np.meshgrid(np.arange(-6.0, 6.0, 0.35), np.arange(1080.0, 1092.0, 0.35))
    wall_xyz = np.column_stack([E0 + ee.ravel(), np.full(ee.size, N0 + 30.0), hh.ravel()])
    wall = PointCloud(wall_xyz, np.full((len(wall_xyz), 3), 255, np.uint8))
    both = PointCloud(np.vstack([far.xyz, wall.xyz]), np.vstack([far.rgb, wall.rgb]))
    r_raw = render(both, camera, point_size=1, occlusion_window=0, fill=False)
    r = render(both, camera, point_size=1, fill=False)
    corners, _ = camera.project(wall_xyz)
    x0, y0 = np.ceil(corners.min(axis=0)).astype(int) + 1
    x1, y1 = np.floor(corners.max(axis=0)).astype(int) - 1
    strip_raw = r_raw.range_m[y0 : y1 + 1, x0 : x1 + 1]
    strip = r.range_m[y0 : y1 + 1, x0 : x1 + 1]
    # without clean-up the far plane shows through the gaps of the wall
    assert np.nansum(strip_raw > 60) > 20
    # with it, every remaining pixel in the wall's image belongs to the wall (30-35 m)
    assert np.nanmax(strip) < 40.0
    assert np.isfinite(strip).sum() > 0.15 * strip.size  # ~1 point per 2.3 x 2.3 px
    # beside the strip, the far plane is kept
    assert r.valid[y0 : y1 + 1, x1 + 5 :].mean() > 0.9
    assert r.valid[y0 : y1 + 1, : x0 - 5].mean() > 0.9


def test_gap_filling_fills_holes_inside_the_surface_only(camera):
    hole = (E0 + 5.0, N0 + 200.0, 3.0)  # 6 m wide hole ~ 5 px at ~230 m range
    r = render(plane_cloud(hole=hole), camera)
    r_nofill = render(plane_cloud(hole=hole), camera, fill=False)
    uv, _ = camera.project(np.array([[hole[0], hole[1], plane_h(hole[0], hole[1])]]))
    cx, cy = np.rint(uv[0]).astype(int)
    assert not r.valid[cy, cx] and np.isnan(r.xyz[cy, cx]).all()
    assert r.filled[cy, cx]
    assert not r_nofill.filled.any() and (r_nofill.image[cy, cx] == 0).all()
    # the filled colour comes from the neighbourhood (within the texture's range, not black)
    neigh = r.image[cy - 4 : cy + 5, cx - 4 : cx + 5][r.valid[cy - 4 : cy + 5, cx - 4 : cx + 5]]
    got = r.image[cy, cx].astype(int)
    assert got[2] == 90  # constant blue channel of the texture
    assert neigh[:, 0].min() - 2 <= got[0] <= neigh[:, 0].max() + 2
    # filled pixels are never valid, and never in the sky
    assert not (r.filled & r.valid).any()
    assert r.filled.mean() < 0.05


def test_point_size_auto_closes_gaps_of_a_sparse_cloud(camera):
    sparse = plane_cloud(spacing=1.5)
    r1 = render(sparse, camera, point_size=1, fill=False)
    ra = render(sparse, camera, fill=False)
    rows = slice(110, 150)  # near part (~110-150 m): 1.5 m spacing ~ 2-3 px
    assert ra.valid[rows].mean() > r1.valid[rows].mean() + 0.2
    assert ra.valid[rows].mean() > 0.9


def test_far_cloud_coordinates_keep_float64_precision(camera, plane_rendering):
    # LV95 coordinates ~2.6e6 m: float32 would quantise them to 0.25 m
    p = plane_rendering.xyz[plane_rendering.valid]
    assert p.dtype == np.float64
    assert np.abs(p[:, 2] - plane_h(p[:, 0], p[:, 1])).max() < 1e-6


def test_npz_roundtrip(tmp_path, plane_rendering):
    path = tmp_path / "work" / "reference_render.npz"
    plane_rendering.save_npz(path)
    back = Rendering.load_npz(path)
    for name in ("image", "xyz", "range_m", "valid", "filled", "point_index"):
        np.testing.assert_array_equal(getattr(back, name), getattr(plane_rendering, name))
    assert [p.name for p in path.parent.iterdir()] == ["reference_render.npz"]


def test_load_npz_errors_name_the_file(tmp_path):
    bad = tmp_path / "broken.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="broken.npz"):
        Rendering.load_npz(bad)
    np.savez(tmp_path / "partial.npz", image=np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(InputError, match="xyz"):
        Rendering.load_npz(tmp_path / "partial.npz")


def test_points_behind_or_outside_are_ignored(camera):
    behind = np.array([[E0, N0 - 50.0, 1000.0], [E0 + 5000.0, N0 + 10.0, 1000.0]])
    cloud = PointCloud(behind, np.full((2, 3), 200, np.uint8))
    r = render(cloud, camera)
    assert not r.valid.any() and not r.filled.any() and (r.point_index == -1).all()


def test_point_index_maps_pixels_to_cloud_points(camera, plane_rendering):
    cloud = plane_cloud()
    r = plane_rendering
    np.testing.assert_array_equal(cloud.xyz[r.point_index[r.valid]], r.xyz[r.valid])
    assert (r.point_index[~r.valid] == -1).all()


# the synthetic sample scene (sample.scene.make_scene); TLV_SAMPLE_DIR overrides the location
SAMPLE = Path(os.environ.get("TLV_SAMPLE_DIR", Path(__file__).resolve().parents[1] / "sample_data"))


@pytest.mark.slow
@pytest.mark.skipif(
    not (SAMPLE / "truth" / "camera.json").is_file(),
    reason="sample_data/ (synthetic scene) not generated",
)
def test_sample_scene_rendering_matches_true_surface():
    import rasterio

    from timelapse_velocity.georeference import backproject
    from timelapse_velocity.pointcloud import read_pointcloud

    laz = sorted(SAMPLE.glob("*.laz"))
    if not laz:
        pytest.skip("sample_data/ holds no LAZ point cloud")
    cam = Camera.load_json(SAMPLE / "truth" / "camera.json")
    r = render(read_pointcloud(laz[0]), cam)
    assert r.valid.mean() > 0.4
    yy, xx = np.nonzero(r.valid)
    rng = np.random.default_rng(0)
    i = rng.choice(len(xx), 3000)
    px = np.column_stack([xx[i], yy[i]]) + rng.uniform(-0.5, 0.5, (3000, 2))
    df = backproject(cam, r, px)
    assert df["valid"].mean() > 0.9
    v = df[df["valid"]]
    with rasterio.open(SAMPLE / "truth" / "dem.tif") as ds:
        dem_h = np.array([s[0] for s in ds.sample(zip(v["E"], v["N"]))])
    # true surface (nearest DEM cell, boulders inside cells): median within 0.1 m
    assert abs(np.median(v["H"] - dem_h)) < 0.1


def test_zbuffer_has_no_vertical_bias_on_grazing_terrain():
    """The kept point's projection is centred on its pixel on average (no front-bucket
    preference): on grazing terrain depth grows fast up the image, and a z-buffer that lets
    nearer depth buckets win would pick points below the pixel centre (mean dv > 0)."""
    cam = Camera.from_pose(240, 160, (E0, N0, 1012.0), 0.0, -3.0, 0.0, focal_px=300.0)
    cloud = plane_cloud(spacing=0.25, n_range=(60.0, 220.0))
    r = render(cloud, cam)
    yy, xx = np.nonzero(r.valid)
    uv, _ = cam.project(r.xyz[yy, xx])
    dv, du = uv[:, 1] - yy, uv[:, 0] - xx
    assert len(dv) > 5000
    assert abs(dv.mean()) < 0.03 and abs(du.mean()) < 0.03  # px
    assert np.abs(dv).max() <= 4.5  # within the largest footprint


def test_strong_barrel_distortion_renders_no_folded_points():
    """Ground 60-80 deg off-axis (beside and below a wide camera with k1 -0.053, k2 -0.016,
    fold at r = 1.645) would fold into the middle of the image; the rendering must stay
    empty, while a point on the axis is rendered."""
    cam = Camera.from_pose(2048, 1536, [E0, N0, 1000.0], 0.0, 0.0, 0.0, 906.0)
    cam.dist[:2] = (-0.0528, -0.0156)
    rng = np.random.default_rng(2)
    ang = np.radians(rng.uniform(60, 80, 5000))
    phi = rng.uniform(0, 2 * np.pi, 5000)
    d_cam = np.column_stack([np.tan(ang) * np.cos(phi), np.tan(ang) * np.sin(phi), np.ones(5000)])
    xyz = cam.C + 50.0 * (d_cam / np.linalg.norm(d_cam, axis=1, keepdims=True)) @ cam.R
    grey = np.full((5000, 3), 200, np.uint8)
    r = render(PointCloud(xyz, grey), cam, fill=False)
    assert not r.valid.any()
    on_axis = cam.C + np.array([[0.0, 0.0, 80.0]]) @ cam.R
    r = render(PointCloud(np.vstack([xyz, on_axis]), np.vstack([grey, grey[:1]])), cam)
    assert r.valid.sum() >= 1


def test_sparse_foreground_is_drawn_as_an_interpolated_surface(camera):
    # 6 m spacing: footprints of ~6-9 px at 130-200 m, more than the splats close
    sparse = plane_cloud(spacing=6.0)
    r = render(sparse, camera, fill=False, interpolate_px=3.0)
    r_splats = render(sparse, camera, fill=False)
    rows = slice(100, 150)
    assert r.valid[rows].mean() > 0.97 and r_splats.valid[rows].mean() < 0.9
    drawn = r.valid & ~r_splats.valid
    assert drawn.sum() > 1000
    # interpolated geometry lies on the plane and images at its own pixel centre
    p = r.xyz[drawn]
    assert np.abs(p[:, 2] - plane_h(p[:, 0], p[:, 1])).max() < 1e-6  # m
    uv, _ = camera.project(p)
    yy, xx = np.nonzero(drawn)
    assert np.hypot(uv[:, 0] - xx, uv[:, 1] - yy).max() < 0.05  # px (triangles in the
    # distorted image: straight there, slightly curved in 3D)
    np.testing.assert_allclose(r.range_m[drawn], np.linalg.norm(p - camera.C, axis=1), rtol=1e-6)
    assert (r.point_index[drawn] >= 0).all()
    with pytest.raises(InputError, match="interpolate_px"):
        render(sparse, camera, interpolate_px=-1.0)


def test_interpolated_surface_does_not_bridge_a_depth_edge(camera):
    # a sparse wall 30 m in front of the camera, before the sparse plane (>= 137 m away):
    # no triangle joins the two, so no pixel gets a depth between them
    ee, hh = np.meshgrid(np.arange(-6.0, 6.0, 1.0), np.arange(1080.0, 1092.0, 1.0))
    wall_xyz = np.column_stack([E0 + ee.ravel(), np.full(ee.size, N0 + 30.0), hh.ravel()])
    plane = plane_cloud(spacing=6.0)
    both = PointCloud(
        np.vstack([plane.xyz, wall_xyz]),
        np.vstack([plane.rgb, np.full((len(wall_xyz), 3), 255, np.uint8)]),
    )
    rng = render(both, camera, fill=False, interpolate_px=3.0).range_m
    assert ((rng > 25) & (rng < 40)).sum() > 3000  # the wall, drawn whole
    assert not ((rng > 40) & (rng < 130)).any()


def _numpy_projection(xyz, camera, lims, near):
    """The projection as numpy evaluates it on float32 arrays (the rule the compiled
    ``_render_kernels.project_points`` follows operation for operation)."""
    R32 = camera.R.astype(np.float32)
    d = [(xyz[:, i] - camera.C[i]).astype(np.float32) for i in range(3)]
    z = R32[2, 0] * d[0] + R32[2, 1] * d[1] + R32[2, 2] * d[2]
    idx = np.flatnonzero(z > np.float32(near))
    d, z = [c[idx] for c in d], z[idx]
    inv = np.float32(1.0) / z
    xn = (R32[0, 0] * d[0] + R32[0, 1] * d[1] + R32[0, 2] * d[2]) * inv
    yn = (R32[1, 0] * d[0] + R32[1, 1] * d[1] + R32[1, 2] * d[2]) * inv
    lim = np.asarray(lims, np.float32)
    keep = (xn >= lim[0]) & (xn <= lim[1]) & (yn >= lim[2]) & (yn <= lim[3])
    keep &= xn * xn + yn * yn <= lim[4]
    idx, xn, yn, z = idx[keep], xn[keep], yn[keep], z[keep]
    k1, k2, p1, p2, k3 = (np.float32(v) for v in camera.dist)
    r2 = xn * xn + yn * yn
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
    K = camera.K.astype(np.float32)
    return idx, K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2], z


def _numpy_zbuffer(u, v, z, size, index, W, H, tol):
    """The two-pass z-buffer in numpy (``np.minimum.at`` over every covered pixel)."""
    zfront = np.full(W * H, np.inf, np.float32)
    keys = np.full(W * H, np.iinfo(np.int64).max, np.int64)
    for pass_ in (1, 2):
        for s in np.unique(size):
            sel = size == s
            us, vs, zs, gs = u[sel], v[sel], z[sel], index[sel]
            half = np.float32((s - 1) / 2.0 - 0.5)
            u0 = np.floor(us - half).astype(np.int64)
            v0 = np.floor(vs - half).astype(np.int64)
            for dy in range(s):
                for dx in range(s):
                    uu, vv = u0 + dx, v0 + dy
                    ok = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
                    lin = vv[ok] * W + uu[ok]
                    if pass_ == 1:
                        np.minimum.at(zfront, lin, zs[ok])
                        continue
                    front = zs[ok] <= zfront[lin] * tol
                    du = us[ok] - uu[ok].astype(np.float32)
                    dv = vs[ok] - vv[ok].astype(np.float32)
                    d2 = du * du + dv * dv
                    d2q = np.minimum(d2 * np.float32(1024), np.float32(65535)).astype(np.int64)
                    np.minimum.at(keys, lin[front], ((d2q << 32) | gs[ok])[front])
    return zfront, keys


def test_compiled_projection_and_zbuffer_follow_the_numpy_rule():
    """The compiled loops (``_render_kernels``) give bit for bit what the same float32
    expressions give in numpy, with distortion and mixed footprints, in any point order."""
    from timelapse_velocity._render_kernels import nearest_centres, nearest_depths, project_points
    from timelapse_velocity.render import _normalised_limits

    rng = np.random.default_rng(7)
    cam = Camera.from_pose(200, 150, (E0, N0 - 120.0, 60.0), 0.0, -20.0, 0.0, focal_px=180.0)
    cam.dist = np.array([-0.12, 0.03, 0.002, -0.001, 0.0])
    xyz = np.column_stack(
        [
            E0 + rng.uniform(-80, 80, 40_000),
            N0 + rng.uniform(-60, 120, 40_000),
            rng.uniform(-10, 40, 40_000),
        ]
    )
    lims = _normalised_limits(cam, margin_px=3.0)
    want = _numpy_projection(xyz, cam, lims, 0.5)
    m = len(xyz)
    idx, u, v, z = np.empty(m, np.int64), *(np.empty(m, np.float32) for _ in range(3))
    args = (cam.C, cam.R.astype(np.float32), cam.K.astype(np.float32))
    n = project_points(
        xyz, *args, cam.dist.astype(np.float32), np.asarray(lims, np.float32),
        np.float32(0.5), idx, u, v, z,
    )  # fmt: skip
    assert 1000 < n < m
    for got, ref in zip((idx[:n], u[:n], v[:n], z[:n]), want):
        np.testing.assert_array_equal(got, ref)
    idx, u, v, z = want
    size = rng.integers(1, 5, len(z)).astype(np.int8)
    tol = np.float32(1.03)
    zf_ref, keys_ref = _numpy_zbuffer(u, v, z, size, idx, 200, 150, tol)
    order = rng.permutation(len(z))  # the minima do not depend on the order
    zf = np.full(200 * 150, np.inf, np.float32)
    keys = np.full(200 * 150, np.iinfo(np.int64).max, np.int64)
    nearest_depths(u[order], v[order], z[order], size[order], 200, 150, zf)
    nearest_centres(u[order], v[order], z[order], size[order], idx[order], 200, 150, zf, tol, keys)
    np.testing.assert_array_equal(zf, zf_ref)
    np.testing.assert_array_equal(keys, keys_ref)
    assert (keys != np.iinfo(np.int64).max).mean() > 0.3
