"""Monthly velocity rasters: values, time weighting, nodata, tags, COG layout, alignment."""

import numpy as np
import pandas as pd
import pytest
import rasterio

from timelapse_velocity.export.rasters import write_monthly_rasters

TZ = "Europe/Zurich"


def ts(s):
    return pd.Timestamp(s, tz=TZ)


def frame(rows):
    df = pd.DataFrame(rows, columns=["E", "N", "t_start", "t_end", "v3d_m_per_day"])
    df["outlier"] = False
    return df


def test_constant_field_gives_constant_cells(tmp_path):
    rng = np.random.default_rng(0)
    e = 2629000 + rng.uniform(0, 40, 200)
    n = 1105000 + rng.uniform(0, 20, 200)
    rows = [(a, b, ts("2022-06-06 12:00"), ts("2022-06-13 12:00"), 0.123) for a, b in zip(e, n)]
    paths = write_monthly_rasters(tmp_path, frame(rows), resolution_m=2.0)
    assert [p.name for p in paths] == ["velocity_2022-06.tif", "velocity_mean.tif"]
    for p in paths:
        with rasterio.open(p) as ds:
            v, cnt = ds.read(1), ds.read(2)
            assert ds.crs.to_epsg() == 2056 and ds.dtypes[0] == "float32"
            assert np.isnan(ds.nodata)
            filled = np.isfinite(v)
            assert filled.sum() > 50 and cnt[filled].sum() == 200
            np.testing.assert_allclose(v[filled], 0.123, atol=1e-6)
            assert (cnt[~filled] == 0).all()
            # grid aligned to multiples of the resolution
            assert ds.transform.a == 2.0 and ds.transform.e == -2.0
            assert ds.transform.c % 2.0 == 0 and ds.transform.f % 2.0 == 0


def test_interval_spanning_two_months_is_time_weighted(tmp_path):
    # same cell: A = 20 days in June at 2 m/d; B = 10 days June + 4 days July at 1 m/d
    rows = [
        (2629000.5, 1105000.5, ts("2022-06-01"), ts("2022-06-21"), 2.0),
        (2629001.5, 1105001.5, ts("2022-06-21"), ts("2022-07-05"), 1.0),
        (2629001.0, 1105001.0, ts("2022-06-01"), ts("2022-06-02"), 99.0),
    ]
    df = frame(rows)
    df.loc[2, "outlier"] = True  # excluded
    paths = write_monthly_rasters(tmp_path, df, resolution_m=2.0)
    got = {}
    for p in paths:
        with rasterio.open(p) as ds:
            assert ds.width == ds.height == 1
            got[p.stem] = (float(ds.read(1)[0, 0]), int(ds.read(2)[0, 0]))
    assert got["velocity_2022-06"][0] == pytest.approx((20 * 2 + 10 * 1) / 30, abs=1e-6)
    assert got["velocity_2022-06"][1] == 2
    assert got["velocity_2022-07"][0] == pytest.approx(1.0, abs=1e-6)
    assert got["velocity_2022-07"][1] == 1
    assert got["velocity_mean"][0] == pytest.approx((20 * 2 + 14 * 1) / 34, abs=1e-6)


def test_nodata_tags_descriptions_and_cog_layout(tmp_path):
    rows = [
        (2629000.0, 1105000.0, ts("2022-06-01"), ts("2022-06-08"), 0.2),
        (2629599.0, 1105599.0, ts("2022-06-01"), ts("2022-06-08"), 0.4),
    ]
    (p, _) = write_monthly_rasters(tmp_path, frame(rows), resolution_m=1.0)
    with rasterio.open(p) as ds:
        assert (ds.width, ds.height) == (600, 600)
        assert ds.descriptions == ("mean 3D velocity (m/day)", "number of intervals")
        tags = ds.tags()
        assert tags["month"] == "2022-06" and tags["units"] == "m/day"
        assert "time-weighted" in tags["method"] and "timelapse-velocity" in tags["software"]
        assert ds.profile["tiled"]
        assert ds.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG"
        assert len(ds.overviews(1)) >= 1
        v = ds.read(1)
        assert np.isnan(v).sum() == 600 * 600 - 2
        assert v[0, 599] == pytest.approx(0.4) and v[599, 0] == pytest.approx(0.2)


def test_gap_fill_within_distance_only(tmp_path):
    rows = [
        (2629000.5, 1105000.5, ts("2022-06-01"), ts("2022-06-08"), 0.3),
        (2629020.5, 1105000.5, ts("2022-06-01"), ts("2022-06-08"), 0.3),
    ]
    (p, _) = write_monthly_rasters(tmp_path, frame(rows), resolution_m=1.0, gap_fill_m=3.0)
    with rasterio.open(p) as ds:
        v, cnt = ds.read(1), ds.read(2)
    assert v.shape == (1, 21)
    np.testing.assert_allclose(v[0, [0, 1, 2, 18, 19, 20]], 0.3, atol=1e-6)
    assert np.isnan(v[0, 8:13]).all()  # farther than 3 m from any data
    assert cnt.sum() == 2
    assert "gaps filled" in rasterio.open(p).tags()["method"]


def test_bad_resolution_names_key(tmp_path):
    rows = [(2629000.0, 1105000.0, ts("2022-06-01"), ts("2022-06-08"), 0.2)]
    with pytest.raises(ValueError, match="raster_resolution_m"):
        write_monthly_rasters(tmp_path, frame(rows), resolution_m=0)


def test_zones_mask_cells_outside(tmp_path):
    import geopandas as gpd
    import shapely

    rows = [
        (2629000.5, 1105000.5, ts("2022-06-01"), ts("2022-06-08"), 0.2),
        (2629009.5, 1105000.5, ts("2022-06-01"), ts("2022-06-08"), 0.4),
    ]
    zones = gpd.GeoDataFrame(
        {"zone": ["moving"]},
        geometry=[shapely.box(2629000, 1104990, 2629005, 1105010)],
        crs="EPSG:2056",
    )
    (p, _) = write_monthly_rasters(tmp_path, frame(rows), resolution_m=1.0, zones=zones)
    with rasterio.open(p) as ds:
        v, cnt = ds.read(1), ds.read(2)
    assert v[0, 0] == pytest.approx(0.2) and np.isnan(v[0, 9]) and cnt[0, 9] == 0
