"""velocities.gpkg: layers, geometry types, CRS, typed fields, counts, styles, metadata."""

import sqlite3
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
import pyogrio
import pytest
from tables import grid_track_row  # tests/ is on sys.path

from timelapse_velocity.export.gpkg import STYLES_DIR, write_gpkg

TZ = "Europe/Zurich"


def make_frames(n_tracks=3, n_frames=4):
    """Synthetic tracks3d (n_tracks x n_frames) and the velocities between consecutive frames."""
    times = pd.date_range("2022-06-06 12:00", periods=n_frames, freq="7D", tz=TZ)
    rows = []
    for tid in range(n_tracks):
        for f, t in enumerate(times):
            rows.append(
                grid_track_row(
                    tid,
                    f,
                    t,
                    name=None,
                    x=100.0 + tid,
                    y=200.0,
                    E=2629000.0 + 10 * tid + 0.1 * f * tid,
                    N=1105000.0 - 0.05 * f * tid,
                    H=2500.0 - 0.01 * f,
                    range_m=800.0,
                    sigma_m=0.02,
                    valid=True,
                    quality=1.0,
                    flags=0,
                )
            )
    t3 = pd.DataFrame(rows)
    vel = []
    for tid, g in t3.groupby("track_id"):
        g = g.sort_values("frame")
        for a, b in zip(g.iloc[:-1].itertuples(), g.iloc[1:].itertuples()):
            d = np.array([b.E - a.E, b.N - a.N, b.H - a.H])
            dt = (b.time - a.time) / pd.Timedelta(days=1)
            vel.append(
                dict(
                    track_id=tid,
                    batch=0,
                    kind="grid",
                    name=None,
                    t_start=a.time,
                    t_end=b.time,
                    dt_days=dt,
                    E=a.E,
                    N=a.N,
                    H=a.H,
                    dx_m=d[0],
                    dy_m=d[1],
                    dz_m=d[2],
                    d3d_m=np.linalg.norm(d),
                    v3d_m_per_day=np.linalg.norm(d) / dt,
                    vh_m_per_day=np.hypot(d[0], d[1]) / dt,
                    vz_m_per_day=d[2] / dt,
                    azimuth_deg=np.degrees(np.arctan2(d[0], d[1])) % 360,
                    plunge_deg=0.0,
                    zone="moving" if tid else "stable",
                    above_lod=bool(tid),
                    sigma_m=0.02,
                    x_px=a.x,
                    y_px=a.y,
                    outlier=False,
                )
            )
    return t3, pd.DataFrame(vel)


def overall_lod(vel: pd.DataFrame, *, n_points: int = 12, method: str = "p95 stable"):
    """A one-row lod table ("all" intervals of the stable zone, 0.004 m/day) over ``vel``."""
    return pd.DataFrame(
        dict(
            zone=["stable"],
            interval=["all"],
            t_start=[vel.t_start.min()],
            t_end=[vel.t_end.max()],
            lod_m_per_day=[0.004],
            lod_m=[0.03],
            n_points=[n_points],
            method=[method],
        )
    )


def validation_rows(**extra) -> pd.DataFrame:
    """A validation.csv table: one GNSS point and the MAE row (columns ``extra`` added)."""
    return pd.DataFrame(
        dict(
            point_id=["P1", "MAE"],
            source=["gnss", None],
            n_epochs=[3, 3],
            E=[2629001.0, np.nan],
            N=[1105001.0, np.nan],
            H=[2501.0, np.nan],
            diff_total_m=[0.05, 0.05],
            v_ref_m_per_day=[0.1, np.nan],
            **extra,
            below_lod=[False, False],
        )
    )


@pytest.fixture
def gpkg(tmp_path):
    t3, vel = make_frames()
    lod = overall_lod(vel)
    val = validation_rows(first=pd.Series([vel.t_start.min(), pd.NaT], dtype=object))
    path = tmp_path / "velocities.gpkg"
    write_gpkg(
        path,
        vel,
        t3,
        lod,
        val,
        crs="EPSG:2056",
        metadata={"project": "test", "lod_rule": "p95 of stable", "rmse_px": 0.8},
    )
    return path, t3, vel


def test_layers_geometry_crs_counts(gpkg):
    path, t3, vel = gpkg
    layers = dict(pyogrio.list_layers(path))
    assert layers["velocities"] == "Point Z"
    assert layers["tracks"] == "LineString Z"
    assert layers["vectors"] == "LineString Z"
    assert layers["lod"] is None
    assert layers["validation"] == "Point Z"
    for name in ("velocities", "tracks", "vectors", "validation"):
        assert pyogrio.read_info(path, layer=name)["crs"] == "EPSG:2056"
    assert pyogrio.read_info(path, layer="velocities")["features"] == len(vel) == 9
    assert pyogrio.read_info(path, layer="vectors")["features"] == len(vel)
    assert pyogrio.read_info(path, layer="tracks")["features"] == 3
    assert pyogrio.read_info(path, layer="lod")["features"] == 1
    vinfo = pyogrio.read_info(path, layer="validation")
    assert vinfo["features"] == 2
    vtypes = dict(zip(vinfo["fields"], vinfo["ogr_types"]))
    assert vtypes["first"] == "OFTDateTime" and vtypes["n_epochs"] in ("OFTInteger", "OFTInteger64")
    v = pyogrio.read_dataframe(path, layer="validation")
    assert v.geometry.iloc[1] is None and v.geometry.iloc[0].x == pytest.approx(2629001.0)


def test_field_types_and_values(gpkg):
    path, _, vel = gpkg
    info = pyogrio.read_info(path, layer="velocities")
    types = dict(zip(info["fields"], info["ogr_types"]))
    subtypes = dict(zip(info["fields"], info["ogr_subtypes"]))
    assert types["t_start"] == types["t_end"] == "OFTDateTime"
    assert types["track_id"] in ("OFTInteger", "OFTInteger64")
    assert types["v3d_m_per_day"] == "OFTReal"
    assert subtypes["above_lod"] == subtypes["outlier"] == "OFSTBoolean"
    assert types["zone"] == "OFTString"
    for f in (
        "dt_days",
        "dx_m",
        "dy_m",
        "dz_m",
        "vh_m_per_day",
        "azimuth_deg",
        "sigma_m",
        "x_px",
        "y_px",
    ):
        assert f in info["fields"]
    df = pyogrio.read_dataframe(path, layer="velocities")
    # times survive as the same instants (stored UTC)
    got = pd.to_datetime(df["t_start"], utc=True).sort_values().to_numpy()
    exp = pd.to_datetime(vel["t_start"], utc=True).sort_values().to_numpy()
    assert (got == exp).all()
    assert df["above_lod"].dtype == bool and df["above_lod"].sum() == vel["above_lod"].sum()
    np.testing.assert_allclose(
        np.sort(df["v3d_m_per_day"]), np.sort(vel["v3d_m_per_day"]), rtol=0, atol=1e-12
    )
    # Point Z at the start position
    z = np.array([g.z for g in df.geometry])
    np.testing.assert_allclose(np.sort(z), np.sort(vel["H"]), atol=1e-9)
    con = sqlite3.connect(path)
    raw = con.execute("SELECT t_start FROM velocities LIMIT 1").fetchone()[0]
    assert raw.endswith("Z")  # GPKG standard: UTC


def test_vectors_end_at_displaced_position(gpkg):
    path, _, vel = gpkg
    df = pyogrio.read_dataframe(path, layer="vectors").sort_values(["track_id", "t_start"])
    v = vel.sort_values(["track_id", "t_start"])
    ends = np.array([g.coords[-1] for g in df.geometry])
    exp = v[["E", "N", "H"]].to_numpy() + v[["dx_m", "dy_m", "dz_m"]].to_numpy()
    np.testing.assert_allclose(ends, exp, atol=1e-6)
    assert "azimuth_deg" in df.columns and "v3d_m_per_day" in df.columns


def test_tracks_mean_velocity(gpkg):
    path, t3, vel = gpkg
    df = pyogrio.read_dataframe(path, layer="tracks").sort_values("track_id")
    exp = vel.groupby("track_id")["v3d_m_per_day"].mean().to_numpy()
    np.testing.assert_allclose(df["v3d_mean_m_per_day"], exp, atol=1e-12)
    assert all(len(g.coords) == 4 for g in df.geometry)


def test_tracks_layer_groups_valid_positions_per_batch_and_track():
    """Lines over each (batch, track_id)'s valid, finite positions in frame order; tracks
    with fewer than two are left out; means without outlier intervals."""
    from timelapse_velocity.export.gpkg import tracks_layer

    t3, vel = make_frames(n_tracks=3, n_frames=4)
    second = t3.assign(batch=1, frame=t3["frame"] + 3, H=t3["H"] - 1.0)  # same ids, batch 1
    t3 = pd.concat([t3, second], ignore_index=True)
    t3.loc[(t3.batch == 0) & (t3.track_id == 1) & (t3.frame == 2), "valid"] = False
    t3.loc[(t3.batch == 0) & (t3.track_id == 2) & (t3.frame == 3), "E"] = np.nan
    t3.loc[(t3.batch == 1) & (t3.track_id == 0) & (t3.frame > 3), "valid"] = False  # 1 left
    t3.loc[(t3.batch == 1) & (t3.track_id == 2), "name"] = "TS05"
    t3 = t3.sample(frac=1.0, random_state=3)  # any order
    vel = vel.assign(outlier=False)
    vel.loc[vel.index[vel.track_id == 1][0], ["outlier", "v3d_m_per_day"]] = [True, 99.0]
    lay = tracks_layer(t3, vel, "EPSG:2056")
    keys = list(zip(lay["batch"], lay["track_id"]))
    assert keys == [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2)]  # (1, 0) left out
    assert lay["n_frames"].tolist() == [4, 3, 3, 4, 4]
    assert lay.loc[4, "name"] == "TS05" and pd.isna(lay.loc[1, "name"])
    line = np.asarray(lay.geometry.iloc[1].coords)  # (0, 1) without frame 2
    g = t3[(t3.batch == 0) & (t3.track_id == 1) & (t3.frame != 2)].sort_values("frame")
    np.testing.assert_allclose(line, g[["E", "N", "H"]].to_numpy())
    assert lay.loc[1, "t_start"] == g["time"].iloc[0] and lay.loc[1, "t_end"] == g["time"].iloc[-1]
    np.testing.assert_allclose(
        lay.loc[1, "d3d_total_m"], np.linalg.norm(line[-1] - line[0]), rtol=1e-12
    )
    ok = vel[(vel.track_id == 1) & ~vel.outlier]
    assert lay.loc[1, "v3d_mean_m_per_day"] == pytest.approx(ok["v3d_m_per_day"].mean(), abs=1e-12)
    assert np.isnan(lay.loc[3, "v3d_mean_m_per_day"])  # no batch-1 intervals


def test_layer_styles_and_metadata(gpkg):
    path, _, _ = gpkg
    layers = dict(pyogrio.list_layers(path))
    assert "layer_styles" in layers  # registered in gpkg_contents, visible to OGR/QGIS
    con = sqlite3.connect(path)
    cols = [r[1] for r in con.execute("PRAGMA table_info(layer_styles)")]
    for c in (
        "f_table_catalog",
        "f_table_schema",
        "f_table_name",
        "f_geometry_column",
        "styleName",
        "styleQML",
        "styleSLD",
        "useAsDefault",
        "description",
        "owner",
        "ui",
        "update_time",
    ):
        assert c in cols
    rows = con.execute(
        "SELECT f_table_name, f_geometry_column, useAsDefault, styleQML FROM layer_styles"
    ).fetchall()
    by = {r[0]: r for r in rows}
    assert {"velocities", "vectors", "tracks"} <= set(by)
    for name in ("velocities", "vectors"):
        assert by[name][1] == "geom" and by[name][2] == 1
        root = ET.fromstring(by[name][3].split("\n", 1)[1])  # skip DOCTYPE line
        temporal = root.find("temporal")
        assert temporal.get("enabled") == "1" and temporal.get("mode") == "2"
        assert temporal.get("startField") == "t_start" and temporal.get("endField") == "t_end"
    assert (
        ET.fromstring(by["velocities"][3].split("\n", 1)[1]).find("renderer-v2").get("attr")
        == "v3d_m_per_day"
    )
    assert 'value="azimuth_deg"' in by["vectors"][3]
    desc = dict(con.execute("SELECT table_name, description FROM gpkg_contents").fetchall())
    assert "m/day" in desc["velocities"] and "EPSG:2056" in desc["velocities"]
    info = pyogrio.read_info(path, layer="velocities")
    assert info["dataset_metadata"]["lod_rule"] == "p95 of stable"
    assert info["dataset_metadata"]["software_version"]


def test_shipped_styles_are_valid_xml():
    for name in ("velocities", "vectors", "tracks"):
        text = (STYLES_DIR / f"{name}.qml").read_text(encoding="utf-8")
        root = ET.fromstring(text.split("\n", 1)[1])
        assert root.tag == "qgis" and root.get("version").startswith("3.22")


def test_missing_column_names_field(tmp_path):
    t3, vel = make_frames()
    with pytest.raises(ValueError, match="v3d_m_per_day"):
        write_gpkg(tmp_path / "x.gpkg", vel.drop(columns="v3d_m_per_day"), t3, None, None)
    assert not (tmp_path / "x.gpkg").exists()


def test_naive_times_rejected(tmp_path):
    t3, vel = make_frames()
    vel["t_start"] = vel["t_start"].dt.tz_localize(None)
    with pytest.raises(ValueError, match="t_start"):
        write_gpkg(tmp_path / "x.gpkg", vel, t3, None, None)


def test_empty_run_still_writes_every_layer_with_schema(tmp_path):
    t3, vel = make_frames()
    p = write_gpkg(tmp_path / "e.gpkg", vel.iloc[:0], t3.iloc[:0], pd.DataFrame(), pd.DataFrame())
    layers = dict(pyogrio.list_layers(p))
    assert layers["velocities"] == "Point Z" and layers["lod"] is None
    info = pyogrio.read_info(p, layer="validation")
    assert info["features"] == 0 and list(info["fields"][:3]) == ["point_id", "source", "n_epochs"]
    assert pyogrio.read_info(p, layer="lod")["ogr_types"][2] == "OFTDateTime"


def test_zones_layer_reprojected(tmp_path):
    import geopandas as gpd
    import shapely

    t3, vel = make_frames()
    zones = gpd.GeoDataFrame(
        {"zone": ["moving"]},
        geometry=[shapely.box(600000, 200000, 600100, 200100)],
        crs="EPSG:21781",
    )  # LV03: shifted by +2e6 / +1e6 in LV95
    p = write_gpkg(tmp_path / "z.gpkg", vel, t3, None, None, zones=zones)
    z = pyogrio.read_dataframe(p, layer="zones")
    assert z.crs.to_epsg() == 2056
    xmin, ymin, _, _ = z.total_bounds
    assert abs(xmin - 2600000) < 2.0 and abs(ymin - 1200000) < 2.0


def test_unknown_crs_names_key(tmp_path):
    t3, vel = make_frames()
    with pytest.raises(ValueError, match="project.crs"):
        write_gpkg(tmp_path / "x.gpkg", vel, t3, None, None, crs="EPSG:999999")
