"""Zones: reading polygons, point assignment, derivation from tracks, writing."""

import geopandas as gpd
import numpy as np
import pandas as pd
import pytest
import shapely

from timelapse_velocity.errors import CRSError, InputError, MissingFileError
from timelapse_velocity.zones import assign_zones, derive_zones, read_zones, write_zones

E0, N0 = 2628000.0, 1105000.0


def lv95_zones():
    return gpd.GeoDataFrame(
        {"Zone": [" Stable", "MOVING"]},
        geometry=[
            shapely.box(E0, N0, E0 + 100, N0 + 100),
            shapely.Point(E0 + 50, N0 + 50).buffer(20),
        ],
        crs="EPSG:2056",
    )


def test_read_zones_normalises_and_transforms_from_lv03(tmp_path):
    z = lv95_zones().to_crs("EPSG:21781")
    p = tmp_path / "zones.gpkg"
    z.to_file(p, layer="zones")
    out = read_zones(p, field="Zone")
    assert out.crs.to_epsg() == 2056
    assert out.zone.tolist() == ["stable", "moving"]
    # LV03 -> LV95 round trip through the grid: polygon back within 1 cm
    assert (
        out.geometry.iloc[0].symmetric_difference(lv95_zones().geometry.iloc[0]).area
        < 100 * 4 * 0.01
    )


@pytest.mark.filterwarnings("ignore:'crs' was not provided")
def test_read_zones_errors(tmp_path):
    with pytest.raises(MissingFileError, match="nothere.gpkg"):
        read_zones(tmp_path / "nothere.gpkg")
    p = tmp_path / "zones.gpkg"
    lv95_zones().to_file(p)
    with pytest.raises(InputError, match=r"zones.gpkg.*field 'zone' not found"):
        read_zones(p)  # field is "Zone", not "zone"
    shp = tmp_path / "nocrs.shp"
    lv95_zones().set_crs(None, allow_override=True).to_file(shp)
    with pytest.raises(CRSError, match=r"nocrs.shp.*no CRS"):
        read_zones(shp, field="Zone")


def test_assign_zones_priority_and_unassigned():
    z = lv95_zones()
    z["zone"] = z["Zone"].str.strip().str.lower()
    E = np.array([E0 + 50, E0 + 5, E0 + 500, np.nan])
    N = np.array([N0 + 50, N0 + 5, N0 + 50, N0])
    # the disc lies inside the stable box: the non-stable zone wins where both contain
    assert assign_zones(E, N, z).tolist() == ["moving", "stable", "unassigned", "unassigned"]


def disc_velocities(seed=0, n=2500, radius=40.0, v_move=0.05, noise=0.004):
    """Per-track velocities on a 200x200 m square, a disc of `radius` moving `v_move`."""
    rng = np.random.default_rng(seed)
    E = E0 + rng.uniform(0, 200, n)
    N = N0 + rng.uniform(0, 200, n)
    inside = np.hypot(E - E0 - 100, N - N0 - 100) < radius
    v = np.abs(rng.normal(0, noise, n)) + np.where(inside, v_move, 0.0)
    return pd.DataFrame(
        {
            "track_id": np.arange(n),
            "E": E,
            "N": N,
            "v3d_m_per_day": v,
            "dt_days": 7.0,
            "sigma_m": 0.03,
        }
    ), inside


@pytest.mark.parametrize("noise_given", [None, 0.015])
def test_derive_zones_recovers_moving_disc(noise_given):
    vel, _ = disc_velocities()
    z = derive_zones(vel, noise_m_per_day=noise_given)
    assert set(z.zone) == {"stable", "moving"} and bool(z.derived.all())
    moving = z[z.zone == "moving"].geometry.iloc[0]
    disc = shapely.Point(E0 + 100, N0 + 100).buffer(40.0)
    iou = moving.intersection(disc).area / moving.union(disc).area
    assert iou > 0.7, iou
    stable = z[z.zone == "stable"].geometry.iloc[0]
    assert stable.intersection(moving).area < 1e-6
    assert stable.area + moving.area > 0.9 * 200 * 200
    if noise_given is None:
        assert 0.004 < z.noise_m_per_day.iloc[0] < 0.02


def test_derive_zones_all_still_gives_only_stable():
    vel, _ = disc_velocities(v_move=0.0)
    z = derive_zones(vel)
    assert z.zone.tolist() == ["stable"]


def test_derive_zones_from_tracks3d_table():
    rng = np.random.default_rng(1)
    rows = []
    t0 = pd.Timestamp("2022-06-06 17:00", tz="Europe/Zurich")
    for tid in range(200):
        e, n = rng.uniform(0, 100, 2)
        mv = e < 50
        for f in range(3):
            rows.append(
                dict(
                    track_id=tid,
                    frame=f,
                    time=t0 + pd.Timedelta(days=7 * f),
                    E=E0 + e + (0.3 * f if mv else 0) + rng.normal(0, 0.005),
                    N=N0 + n,
                    H=2800.0,
                    valid=True,
                    sigma_m=0.02,
                )
            )
    z = derive_zones(pd.DataFrame(rows))
    moving = z[z.zone == "moving"].geometry.iloc[0]
    half = shapely.box(E0, N0, E0 + 50, N0 + 100)
    assert moving.intersection(half).area / moving.union(half).area > 0.7


def test_write_zones_roundtrip(tmp_path):
    vel, _ = disc_velocities()
    z = derive_zones(vel)
    p = write_zones(tmp_path / "sub" / "zones_derived.gpkg", z)
    back = read_zones(p)
    assert back.zone.tolist() == z.zone.tolist()
    assert abs(back.geometry.area.sum() - z.geometry.area.sum()) < 1e-3
    assert not list((tmp_path / "sub").glob(".zones_derived*"))  # no temp file left
