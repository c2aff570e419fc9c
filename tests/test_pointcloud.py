"""Point clouds: LAS/LAZ reading (CRS, colours, errors) and DEM + orthophoto conversion."""

from __future__ import annotations

import warnings

import laspy
import numpy as np
import pytest
from pyproj import CRS
from tables import write_geotiff  # tests/ is on sys.path

from timelapse_velocity.crs import transform_xyz
from timelapse_velocity.errors import CRSError, InputError, MissingFileError
from timelapse_velocity.pointcloud import (
    PointCloud,
    pointcloud_from_dem,
    read_pointcloud,
    write_las,
)


def _cloud(n=500, seed=1, origin=(2628600.0, 1104500.0, 2750.0), crs="EPSG:2056"):
    rng = np.random.default_rng(seed)
    xyz = np.asarray(origin) + rng.uniform(0, 100, (n, 3))
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    return PointCloud(xyz, rgb, crs)


def _raw_las(path, xyz, *, fmt=7, crs=None, rgb16=None, intensity=None, version="1.4"):
    header = laspy.LasHeader(point_format=fmt, version=version)
    header.offsets = np.floor(xyz.min(axis=0)) if len(xyz) else np.zeros(3)
    header.scales = np.array([0.001, 0.001, 0.001])
    if crs:
        header.add_crs(CRS.from_user_input(crs))
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if rgb16 is not None:
        las.red, las.green, las.blue = rgb16.T
    if intensity is not None:
        las.intensity = intensity
    las.write(str(path))


def test_write_read_roundtrip_las_and_laz(tmp_path):
    cloud = _cloud()
    for name in ("c.las", "c.laz"):
        write_las(tmp_path / name, cloud)
        back = read_pointcloud(tmp_path / name)
        np.testing.assert_allclose(back.xyz, cloud.xyz, atol=6e-4)  # 1 mm LAS scale
        np.testing.assert_array_equal(back.rgb, cloud.rgb)  # 8 -> 16 -> 8 bit exact
        assert back.crs == "EPSG:2056" and back.source.endswith(name)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.las", "c.laz"]  # no temp left


def test_bounds_centroid_subsample():
    cloud = _cloud(n=1000)
    b = cloud.bounds
    np.testing.assert_allclose(b[:3], cloud.xyz.min(axis=0))
    np.testing.assert_allclose(b[3:], cloud.xyz.max(axis=0))
    np.testing.assert_allclose(cloud.centroid, cloud.xyz.mean(axis=0))
    sub = cloud.subsample(100, seed=3)
    assert len(sub) == 100
    # every subsampled point is an original point with its colour
    idx = [np.flatnonzero((cloud.xyz == p).all(axis=1))[0] for p in sub.xyz[:10]]
    np.testing.assert_array_equal(cloud.rgb[idx], sub.rgb[:10])
    assert cloud.subsample(5000) is cloud


def test_spacing_of_a_regular_grid():
    ee, nn = np.meshgrid(np.arange(0, 200, 0.5), np.arange(0, 100, 0.5))
    xyz = np.column_stack([ee.ravel(), nn.ravel(), np.zeros(ee.size)])
    cloud = PointCloud(xyz, np.zeros((len(xyz), 3), np.uint8))
    assert cloud.spacing() == pytest.approx(0.5, rel=0.15)


def test_crs_from_file_and_lv03_to_lv95_transform(tmp_path):
    lv03 = np.array(
        [[628600.0, 104500.0, 2750.0], [628700.0, 104650.0, 2800.0], [628650.5, 104580.25, 2777.0]]
    )
    rgb = np.full((3, 3), 200 * 257, np.uint16)
    _raw_las(tmp_path / "lv03.las", lv03, crs="EPSG:21781", rgb16=rgb)
    # the configured crs is only a fallback; the file says LV03
    with pytest.warns(UserWarning, match="EPSG:21781.*EPSG:2056"):
        cloud = read_pointcloud(tmp_path / "lv03.las", crs="EPSG:2056")
    expected = transform_xyz(np.round(lv03, 3), "EPSG:21781", "EPSG:2056")
    np.testing.assert_allclose(cloud.xyz, expected, atol=1e-6)
    # LV95 = LV03 + (2e6, 1e6) to within the ~1 m distortion of the old frame
    np.testing.assert_allclose(cloud.xyz[:, :2] - lv03[:, :2], [[2e6, 1e6]] * 3, atol=2.0)
    np.testing.assert_allclose(cloud.xyz[:, 2], lv03[:, 2], atol=1e-3)  # LN02 heights kept
    assert cloud.crs == "EPSG:2056"
    # same file read without a configured crs: no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_pointcloud(tmp_path / "lv03.las")


def test_las12_geotiff_keys_crs(tmp_path):
    # LAS 1.2 point format 3 carries its CRS as GeoTIFF keys, not WKT
    lv03 = np.array([[628600.0, 104500.0, 2750.0], [628700.0, 104650.0, 2800.0]])
    path = tmp_path / "old.las"
    _raw_las(
        path, lv03, fmt=3, version="1.2", crs="EPSG:21781", rgb16=np.full((2, 3), 100, np.uint16)
    )
    assert "GeoKeyDirectoryVlr" in [type(v).__name__ for v in laspy.read(path).header.vlrs]
    cloud = read_pointcloud(path)
    np.testing.assert_allclose(cloud.xyz, transform_xyz(lv03, "EPSG:21781", "EPSG:2056"), atol=1e-6)
    np.testing.assert_array_equal(cloud.rgb, 100)  # 8-bit values stored in 16 bits


def test_missing_crs_uses_config_or_names_the_key(tmp_path):
    xyz = _cloud().xyz
    path = tmp_path / "nocrs.las"
    _raw_las(path, xyz, rgb16=np.zeros((len(xyz), 3), np.uint16))
    with pytest.raises(CRSError, match=r"nocrs\.las.*pointcloud\.crs"):
        read_pointcloud(path)
    cloud = read_pointcloud(path, crs="EPSG:2056")
    np.testing.assert_allclose(cloud.xyz, xyz, atol=6e-4)


def test_colour_scaling_16_bit_and_8_bit_in_16(tmp_path):
    xyz = _cloud(n=4).xyz
    full = np.array([[65535, 0, 32768], [257, 512, 1024]] * 2, np.uint16)
    _raw_las(tmp_path / "c16.las", xyz, crs="EPSG:2056", rgb16=full)
    np.testing.assert_array_equal(
        read_pointcloud(tmp_path / "c16.las").rgb, [[255, 0, 128], [1, 2, 4]] * 2
    )
    small = np.array([[255, 0, 128], [1, 2, 4]] * 2, np.uint16)  # 8-bit values in 16 bits
    _raw_las(tmp_path / "c8.las", xyz, crs="EPSG:2056", rgb16=small)
    np.testing.assert_array_equal(read_pointcloud(tmp_path / "c8.las").rgb, small)


def test_no_rgb_error_suggests_intensity_and_intensity_works(tmp_path):
    xyz = _cloud(n=200).xyz
    inten = np.linspace(0, 1000, 200).astype(np.uint16)
    path = tmp_path / "grey.las"
    _raw_las(path, xyz, fmt=6, crs="EPSG:2056", intensity=inten)
    with pytest.raises(InputError, match=r"grey\.las.*pointcloud\.colour.*intensity"):
        read_pointcloud(path, colour="rgb")
    cloud = read_pointcloud(path, colour="intensity")
    g = cloud.rgb
    assert (g[:, 0] == g[:, 1]).all() and (g[:, 1] == g[:, 2]).all()
    assert g[0, 0] == 0 and g[-1, 0] == 255 and np.all(np.diff(g[:, 0].astype(int)) >= 0)
    assert abs(int(g[100, 0]) - 128) <= 3  # linear stretch between 1st and 99th percentile


def test_empty_and_missing_files(tmp_path):
    path = tmp_path / "empty.las"
    _raw_las(path, np.zeros((0, 3)), crs="EPSG:2056", rgb16=np.zeros((0, 3), np.uint16))
    with pytest.raises(InputError, match=r"empty\.las.*empty"):
        read_pointcloud(path)
    with pytest.raises(MissingFileError, match="nothere.laz"):
        read_pointcloud(tmp_path / "nothere.laz")
    (tmp_path / "junk.las").write_bytes(b"junk" * 100)
    with pytest.raises(InputError, match="junk.las"):
        read_pointcloud(tmp_path / "junk.las")
    with pytest.raises(InputError, match="pointcloud.colour"):
        read_pointcloud(path, colour="hsv")


def test_chunked_read_matches_single_read(tmp_path, monkeypatch):
    import timelapse_velocity.pointcloud as pc

    cloud = _cloud(n=1000)
    write_las(tmp_path / "c.laz", cloud)
    monkeypatch.setattr(pc, "CHUNK_POINTS", 128)  # 8 chunks
    back = read_pointcloud(tmp_path / "c.laz")
    np.testing.assert_allclose(back.xyz, cloud.xyz, atol=6e-4)
    np.testing.assert_array_equal(back.rgb, cloud.rgb)


# ---- DEM + orthophoto ------------------------------------------------------------------
def _write_tif(path, array, transform, crs, nodata=None):
    write_geotiff(path, array, crs=crs, transform=transform, nodata=nodata)


def test_pointcloud_from_dem_and_ortho(tmp_path):
    from affine import Affine

    e0, n0 = 2628600.0, 1104600.0
    # DEM: 2 m cells, 6 x 5 cells, H = 2700 + 0.5 * col + 2 * row; one nodata cell
    dem = (2700.0 + 0.5 * np.arange(6)[None, :] + 2.0 * np.arange(5)[:, None]).astype(np.float32)
    dem[1, 2] = -9999.0
    _write_tif(tmp_path / "dem.tif", dem, Affine(2.0, 0, e0, 0, -2.0, n0), "EPSG:2056", -9999.0)
    # ortho: 0.5 m pixels (4 x 4 per DEM cell); red = DEM column * 40, green = row * 50
    oc, orow = np.meshgrid(np.arange(24), np.arange(20))
    ortho = np.stack([(oc // 4) * 40, (orow // 4) * 50, np.full_like(oc, 7)]).astype(np.uint8)
    _write_tif(tmp_path / "ortho.tif", ortho, Affine(0.5, 0, e0, 0, -0.5, n0), "EPSG:2056")

    cloud = pointcloud_from_dem(
        tmp_path / "dem.tif", tmp_path / "ortho.tif", project_crs="EPSG:2056"
    )
    assert len(cloud) == 29 and cloud.crs == "EPSG:2056"
    col = np.rint((cloud.xyz[:, 0] - e0 - 1.0) / 2.0).astype(int)
    row = np.rint((n0 - cloud.xyz[:, 1] - 1.0) / 2.0).astype(int)
    np.testing.assert_allclose(cloud.xyz[:, 0], e0 + 1.0 + 2.0 * col, atol=1e-9)  # centres
    np.testing.assert_allclose(cloud.xyz[:, 2], 2700.0 + 0.5 * col + 2.0 * row, atol=1e-4)
    assert not ((col == 2) & (row == 1)).any()  # nodata dropped
    np.testing.assert_array_equal(cloud.rgb[:, 0], col * 40)
    np.testing.assert_array_equal(cloud.rgb[:, 1], row * 50)
    assert (cloud.rgb[:, 2] == 7).all()

    # step=2: every 2nd cell; the colour averages a 2 x 2 cell footprint centred on it
    c2 = pointcloud_from_dem(
        tmp_path / "dem.tif", tmp_path / "ortho.tif", project_crs="EPSG:2056", step=2
    )
    assert len(c2) == 9
    i = np.argmin(np.hypot(c2.xyz[:, 0] - (e0 + 5), c2.xyz[:, 1] - (n0 - 5)))  # cell (2, 2)
    np.testing.assert_allclose(c2.xyz[i], [e0 + 5, n0 - 5, 2705.0], atol=1e-4)
    # columns 1.5..3.5 -> (0.5 * 40 + 80 + 0.5 * 120) / 2 = 80; rows likewise -> 100
    np.testing.assert_array_equal(c2.rgb[i], [80, 100, 7])

    # LV95 project, DEM in LV03: coordinates transformed
    _write_tif(
        tmp_path / "dem03.tif",
        dem,
        Affine(2.0, 0, e0 - 2e6, 0, -2.0, n0 - 1e6),
        "EPSG:21781",
        -9999.0,
    )
    _write_tif(
        tmp_path / "ortho03.tif", ortho, Affine(0.5, 0, e0 - 2e6, 0, -0.5, n0 - 1e6), "EPSG:21781"
    )
    c3 = pointcloud_from_dem(
        tmp_path / "dem03.tif", tmp_path / "ortho03.tif", project_crs="EPSG:2056"
    )
    lv03 = c3.xyz.copy()
    np.testing.assert_allclose(c3.xyz[:, :2], cloud.xyz[:, :2], atol=2.0)
    back = transform_xyz(lv03, "EPSG:2056", "EPSG:21781")
    assert np.abs(back[:, 0] - (e0 - 2e6 + 1.0)).min() < 1e-3  # a cell centre in LV03
    np.testing.assert_array_equal(c3.rgb, cloud.rgb)


def test_dem_missing_files_and_crs(tmp_path):
    from affine import Affine

    with pytest.raises(MissingFileError, match=r"pointcloud\.dem"):
        pointcloud_from_dem(tmp_path / "no.tif", tmp_path / "no2.tif", project_crs="EPSG:2056")
    dem = np.full((3, 3), 2700.0, np.float32)
    _write_tif(tmp_path / "dem.tif", dem, Affine(2.0, 0, 2628600.0, 0, -2.0, 1104600.0), None)
    _write_tif(
        tmp_path / "ortho.tif",
        np.zeros((3, 12, 12), np.uint8),
        Affine(0.5, 0, 2628600.0, 0, -0.5, 1104600.0),
        None,
    )
    with pytest.raises(CRSError, match=r"dem\.tif.*pointcloud\.crs"):
        pointcloud_from_dem(tmp_path / "dem.tif", tmp_path / "ortho.tif", project_crs="EPSG:2056")
    cloud = pointcloud_from_dem(
        tmp_path / "dem.tif", tmp_path / "ortho.tif", project_crs="EPSG:2056", crs="EPSG:2056"
    )
    assert len(cloud) == 9
