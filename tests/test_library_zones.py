"""Zones built in memory (polygons, point-id lists, label rasters) and velocities from a
3D point table built by hand: points inside / outside, counts and medians against truth."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import shapely
from tables import write_geotiff  # tests/ is on sys.path

from timelapse_velocity import (
    compute_velocities,
    label_points,
    zones_from_point_ids,
    zones_from_polygons,
    zones_from_raster,
    zones_in_image,
)
from timelapse_velocity.errors import CRSError, InputError
from timelapse_velocity.zones import ImageZones, PointZones

E0, N0 = 2_628_600.0, 1_104_600.0


def test_polygons_from_vertices_and_shapes_label_points_inside_and_outside():
    z = zones_from_polygons(
        {
            "Moving": [(E0, N0), (E0 + 100, N0), (E0 + 100, N0 + 50), (E0, N0 + 50)],
            "stable": shapely.box(E0 + 200, N0, E0 + 300, N0 + 50),
        }
    )
    assert list(z["zone"]) == ["moving", "stable"] and z.crs.to_epsg() == 2056
    pts = pd.DataFrame(
        {
            "E": [E0 + 10, E0 + 99, E0 + 150, E0 + 250, np.nan],
            "N": [N0 + 10, N0 + 49, N0 + 10, N0 + 25, N0],
        }
    )
    assert list(label_points(pts, z)) == ["moving", "moving", "unassigned", "stable", "unassigned"]
    # the same square given in LV03 (EPSG:21781) lands on the LV95 points (2e6 / 1e6 apart,
    # the CHENyx06 residual well below a metre)
    lv03 = zones_from_polygons(
        {"moving": shapely.box(E0 - 2e6, N0 - 1e6, E0 - 2e6 + 100, N0 - 1e6 + 50)}, crs="EPSG:21781"
    )
    assert list(label_points(pts, lv03)) == ["moving", "moving"] + ["unassigned"] * 3
    assert abs(lv03.geometry.iloc[0].area - 5000.0) < 1.0
    with pytest.raises(InputError, match="'moving'.*>= 3"):
        zones_from_polygons({"moving": [(E0, N0), (E0 + 1, N0)]})
    with pytest.raises(InputError, match="mapping"):
        zones_from_polygons({})


def test_point_id_lists_label_tracks_by_id_or_name():
    z = zones_from_point_ids({"moving": [3, 5, "7"], "Stable": [1.0, np.int64(2)]})
    assert isinstance(z, PointZones) and z.names() == ["moving", "stable"]
    t = pd.DataFrame({"track_id": np.arange(9), "name": list("abcdefghi")})
    expect = [
        "unassigned",
        "stable",
        "stable",
        "moving",
        "unassigned",
        "moving",
        "unassigned",
        "moving",
        "unassigned",
    ]
    assert list(label_points(t, z)) == expect
    by_name = zones_from_point_ids({"moving": ["b", "i"]}, key="name")
    assert (label_points(t, by_name) == "moving").sum() == 2
    with pytest.raises(InputError, match="'3'.*'moving' and 'stable'"):
        zones_from_point_ids({"moving": [3], "stable": [3]})
    with pytest.raises(InputError, match="no column 'name'"):
        label_points(t[["track_id"]], by_name)
    with pytest.raises(InputError, match="key"):
        zones_from_point_ids({"moving": [1]}, key="point")


def test_image_raster_labels_reference_pixels():
    codes = np.zeros((40, 60), np.int32)
    codes[5:20, 10:30] = 1  # moving: 15 x 20 = 300 px
    codes[25:35, 40:55] = 2  # stable: 10 x 15 = 150 px
    codes[0, 0] = 9  # an unlisted value: unassigned
    z = zones_from_raster(codes, {1: "moving", 2: "stable"})
    assert isinstance(z, ImageZones) and z.shape == (40, 60)
    assert z.mask("moving").sum() == 300 and z.mask("stable").sum() == 150
    assert z.mask("moving", "stable").sum() == 450
    xy = np.array([[10, 5], [29.4, 19.4], [29.6, 10], [47, 30], [0, 0], [-3, 10], [np.nan, 1]])
    labels = "moving moving unassigned stable unassigned unassigned unassigned".split()
    assert list(z.label_pixels(xy)) == labels
    v = pd.DataFrame({"x_px": xy[:4, 0], "y_px": xy[:4, 1]})
    assert list(label_points(v, z)) == ["moving", "moving", "unassigned", "stable"]
    with pytest.raises(InputError, match=r"no cell holds a label value of \[3\]"):
        zones_from_raster(codes, {3: "moving"})


def test_map_raster_becomes_polygons_in_the_project_crs(tmp_path):
    from rasterio.transform import from_origin

    data = np.zeros((20, 30), np.uint8)
    data[:, :12] = 1  # moving: 20 x 12 cells of 2 m -> 960 m2
    data[:, 20:] = 2  # stable: 20 x 10 cells -> 800 m2
    data[0, 25] = 255  # nodata: left out of the stable zone
    p = tmp_path / "zones_lv95.tif"
    write_geotiff(
        p, data, crs="EPSG:2056", transform=from_origin(E0, N0 + 40, 2.0, 2.0), nodata=255
    )
    z = zones_from_raster(p, {1: "moving", 2: "stable"})
    assert sorted(z["zone"]) == ["moving", "stable"] and z.crs.to_epsg() == 2056
    area = dict(zip(z["zone"], z.geometry.area))
    assert area["moving"] == pytest.approx(960.0) and area["stable"] == pytest.approx(796.0)
    labels = "moving moving unassigned stable unassigned unassigned".split()
    pts = pd.DataFrame(
        {
            "E": [E0 + 1, E0 + 23.9, E0 + 30, E0 + 59, E0 + 51, E0 + 100],
            "N": [N0 + 1, N0 + 39, N0 + 20, N0 + 1, N0 + 39, N0 + 1],
        }
    )
    assert list(label_points(pts, z)) == labels
    # the same map in LV03: reprojected onto the LV95 points
    p3 = tmp_path / "zones_lv03.tif"
    write_geotiff(
        p3,
        data,
        crs="EPSG:21781",
        transform=from_origin(E0 - 2e6, N0 - 1e6 + 40, 2.0, 2.0),
        nodata=255,
    )
    z3 = zones_from_raster(p3, {1: "moving", 2: "stable"})
    assert list(label_points(pts.iloc[[0, 3]], z3)) == ["moving", "stable"]
    # no CRS: identity transform -> the reference image; a geotransform alone is an error
    p_img = tmp_path / "painted.tif"
    write_geotiff(p_img, data, crs=None, transform=from_origin(0, 0, 1, -1))
    assert isinstance(zones_from_raster(p_img, {1: "moving"}), ImageZones)
    p_geo = tmp_path / "no_crs.tif"
    write_geotiff(p_geo, data, crs=None, transform=from_origin(E0, N0, 2.0, 2.0))
    with pytest.raises(CRSError, match="no CRS"):
        zones_from_raster(p_geo, {1: "moving"})
    assert zones_from_raster(p_geo, {1: "moving"}, crs="EPSG:2056").crs.to_epsg() == 2056


def test_polygons_seen_in_the_image_through_an_xyz_map():
    # a 20 x 30 px "rendering" looking straight down: pixel (x, y) sees E0 + x, N0 + 100 - y
    ys, xs = np.mgrid[0:20, 0:30].astype(float)
    xyz = np.dstack([E0 + xs, N0 + 100 - ys, np.full(xs.shape, 2800.0)])
    xyz[0, 0] = np.nan  # sky
    polys = zones_from_polygons(
        {
            "moving": shapely.box(E0 - 0.5, N0 + 80.5, E0 + 9.5, N0 + 100.5),
            "stable": shapely.box(E0 + 19.5, N0 + 80.5, E0 + 30, N0 + 101),
        }
    )
    z = zones_in_image(xyz, polys)
    assert z.mask("moving").sum() == 20 * 10 - 1 and z.mask("stable").sum() == 20 * 10
    assert list(z.label_pixels([[0, 0], [5, 5], [15, 5], [25, 5]])) == [
        "unassigned",
        "moving",
        "unassigned",
        "stable",
    ]


def _tracks3d(n_stable=20, n_moving=30, v_moving=0.2, days=7.0, frames=4, seed=0):
    """A hand-built 3D point table: stable points with 2 mm noise, moving points going
    east at ``v_moving`` m/day; track ids 0.. (stable first); pixels x = track id."""
    rng = np.random.default_rng(seed)
    rows = []
    t0 = pd.Timestamp("2022-06-01T12:00", tz="Europe/Zurich")
    for i in range(n_stable + n_moving):
        moving = i >= n_stable
        for f in range(frames):
            rows.append(
                {
                    "track_id": i,
                    "frame": f,
                    "time": t0 + pd.Timedelta(days=days * f),
                    "E": E0
                    + 10 * i
                    + (v_moving * days * f if moving else 0.0)
                    + rng.normal(0, 0.002),
                    "N": N0 + rng.normal(0, 0.002),
                    "H": 2800.0,
                    "valid": True,
                    "x": float(i),
                    "y": 10.0,
                    "name": f"P{i}",
                    "kind": "grid",
                }
            )
    return pd.DataFrame(rows)


def test_velocities_from_a_hand_built_table_with_point_id_and_image_zones():
    t = _tracks3d()
    ids = zones_from_point_ids({"stable": range(20), "moving": range(20, 50)})
    k = compute_velocities(t, ids)
    v = k.velocities
    assert k.settings["zones_source"] == "point_ids"
    assert (v["zone"] == "moving").sum() == 30 * 3 and (v["zone"] == "stable").sum() == 20 * 3
    assert v.loc[v["zone"] == "moving", "v3d_m_per_day"].median() == pytest.approx(0.2, abs=0.001)
    lod = float(k.lod.loc[k.lod["interval"] == "all", "lod_m_per_day"].iloc[0])
    assert 0.0 < lod < 0.002  # 2 mm noise per position over 7 days
    assert v.loc[v["zone"] == "moving", "above_lod"].all()
    # the same zones as an image raster over the points' reference pixels x = track id
    codes = np.zeros((20, 60), np.int32)
    codes[:, :20], codes[:, 20:50] = 2, 1
    ki = compute_velocities(t, zones_from_raster(codes, {1: "moving", 2: "stable"}))
    assert ki.settings["zones_source"] == "image"
    np.testing.assert_array_equal(ki.velocities["zone"].to_numpy(), v["zone"].to_numpy())
    assert ki.settings["lod_m_per_day"] == pytest.approx(k.settings["lod_m_per_day"])


@pytest.mark.parametrize("drop", ["valid", "time", "E"])
def test_a_missing_column_of_the_table_is_named(drop):
    with pytest.raises(InputError, match=f"lacks column.*'{drop}'"):
        compute_velocities(_tracks3d().drop(columns=[drop]), None)


def test_wrong_column_types_are_named():
    t = _tracks3d()
    with pytest.raises(InputError, match="'valid' must be bool"):
        compute_velocities(t.assign(valid="yes"), None)
    with pytest.raises(InputError, match="'H' must be numeric"):
        compute_velocities(t.assign(H="2800"), None)
    with pytest.raises(InputError, match="timezone-aware"):
        compute_velocities(t.assign(time=t["time"].dt.tz_localize(None)), None)
