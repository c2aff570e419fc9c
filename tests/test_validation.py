"""Validation: survey reading (mapping, CRS, bad rows, units) and comparison with known truth."""

import numpy as np
import pandas as pd
import pytest
from conftest import REAL as REAL_DATA  # tests/ is on sys.path
from output_contract import VALIDATION_FIELDS  # tests/ is on sys.path
from tables import point_rows  # tests/ is on sys.path

from timelapse_velocity.errors import InputError
from timelapse_velocity.validation import (
    SurveyRowWarning,
    fit_line,
    match_epochs,
    read_survey,
    validate,
    velocity_series,
)

REAL = REAL_DATA
TZ = "Europe/Zurich"


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_read_survey_lv03_with_mapping_and_bad_rows(tmp_path):
    p = write(
        tmp_path,
        "ts.csv",
        "Punkt;Datum;Y;X;Z\n"
        "P1;06.06.2022 12:00;628000.00;105000.00;2800.0\n"
        "P1;13.06.2022 12:00;628000.50;104999.80;2799.9\n"
        "P2;32.06.2022 12:00;628010.00;105010.00;2801.0\n"
        "P2;13.06.2022 12:00;abc;105010.00;2801.0\n"
        "P2;20.06.2022 12:00;628010.00;105010.00;2801.0\n",
    )
    cols = {"point_id": "Punkt", "time": "Datum", "E": "Y", "N": "X", "H": "Z"}
    with pytest.warns(SurveyRowWarning, match=r"row 4: unparseable time.*row 5: non-numeric Y"):
        s = read_survey(
            p,
            crs="EPSG:21781",
            columns=cols,
            dayfirst=True,
            time_format="%d.%m.%Y %H:%M",
            source="TS",
        )
    assert s.columns.tolist() == ["point_id", "time", "E", "N", "H", "source"]
    assert len(s) == 3 and s.point_id.tolist() == ["P1", "P1", "P2"]
    assert abs(s.E[0] - 2627999.37) < 0.01 and abs(s.N[0] - 1104999.67) < 0.01
    assert s.H[0] == 2800.0
    assert s.time[0] == pd.Timestamp("2022-06-06 12:00", tz=TZ)
    assert str(s.time.dt.tz) == TZ and (s.source == "TS").all()


def test_read_survey_errors(tmp_path):
    good = "point_id,time,E,N,H\nA,2022-06-06T12:00,2628000,1105000,2800\n"
    p = write(tmp_path, "s.csv", good)
    assert len(read_survey(p, crs="EPSG:2056")) == 1
    swapped = write(tmp_path, "sw.csv", "point_id,time,E,N,H\nA,2022-06-06,1105000,2628000,2800\n")
    with pytest.raises(InputError, match=r"sw.csv.*swapped.*column E"):
        read_survey(swapped, crs="EPSG:2056")
    km = write(tmp_path, "km.csv", "point_id,time,E,N,H\nA,2022-06-06,2628.0,1105.0,2.8\n")
    with pytest.raises(InputError, match=r"km.csv.*column E.*look like km"):
        read_survey(km, crs="EPSG:2056")
    assert read_survey(km, crs="EPSG:2056", units="km").E[0] == 2628000.0
    bad = write(tmp_path, "bad.csv", "point_id,time,E,N,H\nA,never,2628000,1105000,2800\n")
    with pytest.raises(InputError, match=r"bad.csv.*no usable survey row.*row 2"):
        read_survey(bad, crs="EPSG:2056")
    with pytest.raises(InputError, match=r"s.csv.*\[validation.columns.H\]"):
        read_survey(p, crs="EPSG:2056", columns={"H": "height"})
    with pytest.raises(InputError, match=r"s.csv.*\[validation.crs\].*unknown CRS"):
        read_survey(p, crs="EPSG:0")


def test_read_survey_from_gpkg_point_layer(tmp_path):
    import geopandas as gpd
    import shapely

    g = gpd.GeoDataFrame(
        {"point_id": ["G1", "G1"], "time": ["2022-06-06 12:00+02:00", "2022-06-13 12:00+02:00"]},
        geometry=[shapely.Point(628000, 105000, 2800), shapely.Point(628001, 105000, 2800)],
        crs="EPSG:21781",
    )
    p = tmp_path / "gnss.gpkg"
    g.to_file(p)
    s = read_survey(p, crs=None)
    assert abs(s.E[0] - 2627999.37) < 0.01 and s.H[1] == 2800.0
    assert s.source[0] == "gnss"


def synthetic_pair(theta_deg=10.0, offset=(0.3, -0.2, 0.1), d_perp=0.02):
    """Survey + image trajectories of 2 points with known movement, direction error, offset."""
    t_img = pd.date_range("2022-06-06 17:00", periods=5, freq="7D", tz=TZ)
    t_ref = t_img + pd.Timedelta(days=1)  # survey 1 day after each image epoch
    u = np.array([2.0, -1.0, -0.5])
    u /= np.linalg.norm(u)
    w = np.cross(u, [0, 0, 1.0])
    w /= np.linalg.norm(w)
    step = 0.35  # m per week along u
    base = np.array([2628100.0, 1104600.0, 2850.0])
    s = step * np.arange(5)
    wig = d_perp * np.array([1, -1, 0, -1, 1])  # perpendicular wiggle, uncorrelated with s
    ref = base + np.outer(s, u) + np.outer(wig, w)
    th = np.radians(theta_deg)
    u_img = np.cos(th) * u + np.sin(th) * w
    img = base + np.asarray(offset) + np.outer(s, u_img)
    survey = point_rows("GPS1", t_ref, ref, source="GNSS")
    traj = pd.DataFrame(
        {"point_id": "GPS1", "time": t_img, "E": img[:, 0], "N": img[:, 1], "H": img[:, 2]}
    )
    still = pd.DataFrame(
        {
            "point_id": "ST1",
            "time": t_ref,
            "E": base[0] + 50,
            "N": base[1],
            "H": base[2],
            "source": "TS",
        }
    )
    still_img = pd.DataFrame(
        {"point_id": "ST1", "time": t_img, "E": base[0] + 50.05, "N": base[1], "H": base[2] + 0.02}
    )
    return (
        pd.concat([survey, still], ignore_index=True),
        pd.concat([traj, still_img], ignore_index=True),
        ref,
        img,
        u,
        u_img,
        step,
    )


def test_validate_known_offset_and_direction():
    survey, traj, ref, img, u, u_img, step = synthetic_pair()
    out = validate(survey, traj, lod_m_per_day=0.01)
    assert out.columns[: len(VALIDATION_FIELDS)].tolist() == VALIDATION_FIELDS
    r = out.set_index("point_id").loc["GPS1"]
    m_ref, m_img = 4 * step * u, 4 * step * u_img
    assert r.n_epochs == 5
    np.testing.assert_allclose([r.diff_x_m, r.diff_y_m, r.diff_z_m], m_img - m_ref, atol=1e-6)
    assert abs(r.diff_total_m - np.linalg.norm(m_img - m_ref)) < 1e-6
    assert abs(r.diff_direction_deg - 10.0) < 1e-6
    assert abs(r.sd_line_ref_m - 0.02 * np.sqrt(4 / 5)) < 1e-6  # rms of the wiggle
    assert r.sd_line_img_m < 1e-6
    # centroids differ by the offset plus the mean progress along the two directions
    c_off = np.linalg.norm(np.array([0.3, -0.2, 0.1]) + 2 * step * (u_img - u))
    assert abs(r.centroid_offset_m - c_off) < 1e-6
    assert abs(r.v_ref_m_per_day - 4 * step / 28) < 1e-6
    assert abs(r.v_img_m_per_day - 4 * step / 28) < 1e-6
    assert r["first"] == pd.Timestamp("2022-06-07 17:00", tz=TZ)
    assert not r.below_lod
    st = out.set_index("point_id").loc["ST1"]
    assert st.below_lod and abs(st.centroid_offset_m - np.hypot(0.05, 0.02)) < 1e-6
    mae = out.iloc[-1]
    assert mae.point_id == "MAE"
    assert abs(mae.centroid_offset_m - (c_off + np.hypot(0.05, 0.02)) / 2) < 1e-6
    assert abs(mae.diff_direction_deg - 10.0) < 1e-6  # ST1 does not move: NaN angle


def test_validate_reduces_patch_rows_to_their_median():
    survey, traj, *_ = synthetic_pair()
    # per epoch 25 patch rows: 12 above, 12 below (symmetric per coordinate), 1 exact
    rows = []
    for _, r in traj.iterrows():
        for s_ in (-1, 1):
            for k in range(12):
                rows.append(
                    {
                        **r,
                        "E": r.E + s_ * (k + 1) * 0.01,
                        "N": r.N - s_ * (k + 1) * 0.02,
                        "H": r.H + s_ * 0.03,
                    }
                )
        rows.append(dict(r))
    patch_df = pd.DataFrame(rows)
    a = validate(survey, traj, lod_m_per_day=0.01)
    b = validate(survey, patch_df, lod_m_per_day=0.01)
    cols = ["diff_x_m", "diff_y_m", "diff_z_m", "diff_direction_deg", "centroid_offset_m"]
    np.testing.assert_allclose(
        b[cols].to_numpy(float), a[cols].to_numpy(float), atol=1e-9, equal_nan=True
    )


def test_match_nearest_tolerance_and_interpolate():
    t_img = pd.date_range("2022-06-06", periods=3, freq="7D", tz=TZ)
    img = pd.DataFrame({"time": t_img, "E": [0.0, 7.0, 14.0], "N": 0.0, "H": 0.0})
    ref = pd.DataFrame(
        {
            "time": t_img + pd.to_timedelta([0.5, 5.0, -1.0], unit="D"),
            "E": [0.0, 1.0, 2.0],
            "N": 0.0,
            "H": 0.0,
        }
    )
    rx, ix, rt, it = match_epochs(ref, img, tolerance_days=3.5)
    assert rx[:, 0].tolist() == [0.0, 2.0] and ix[:, 0].tolist() == [0.0, 14.0]
    rx, ix, rt, it = match_epochs(ref, img, tolerance_days=3.5, match="interpolate")
    np.testing.assert_allclose(ix[:, 0], [0.5, 12.0, 13.0])
    with pytest.raises(InputError, match="match"):
        match_epochs(ref, img, match="spline")


def test_validate_point_without_trajectory_gets_note():
    survey, traj, *_ = synthetic_pair()
    out = validate(survey, traj[traj.point_id == "GPS1"], lod_m_per_day=0.01)
    st = out.set_index("point_id").loc["ST1"]
    assert st.n_epochs == 0 and "no image trajectory" in st.note and np.isnan(st.diff_x_m)


def test_fit_line_and_velocity_series():
    p = np.array([[0, 0, 0], [1, 1, 0], [2, 2, 0.0]])
    c, u, sd = fit_line(p)
    assert abs(abs(u @ np.array([1, 1, 0]) / np.sqrt(2)) - 1) < 1e-12 and sd < 1e-12
    s = pd.DataFrame(
        {
            "point_id": "A",
            "time": pd.date_range("2022-01-01", periods=3, freq="2D", tz=TZ),
            "E": [0.0, 0.3, 0.3],
            "N": [0.0, 0.4, 0.4],
            "H": [0.0, 0.0, 1.0],
        }
    )
    v = velocity_series(s)
    np.testing.assert_allclose(v.v_m_per_day, [0.25, 0.5])
    np.testing.assert_allclose(v.dt_days, [2.0, 2.0])


@pytest.mark.real
@pytest.mark.skipif(not (REAL / "Fixed_GPS.csv").exists(), reason=f"real data {REAL_DATA} absent")
def test_real_fixed_gps_velocity_series_matches_published_column():
    path = REAL / "Fixed_GPS.csv"
    cols = {"time": ["DATE", "TIME GPS"], "E": "Y", "N": "X", "H": "H"}
    s = read_survey(
        path,
        crs="EPSG:2056",
        columns=cols,
        time_format="%d/%m/%Y %H:%M",
        source="GNSS boulder",
        timezone="UTC",
    )  # TIME GPS: UTC, no DST
    assert len(s) == 98 and s.point_id.unique().tolist() == ["GNSS boulder"]
    assert 2628860 < s.E.min() < s.E.max() < 2628880  # X column = northing is mapped
    v = velocity_series(s)
    raw = pd.read_csv(path, encoding="utf-8-sig")
    step_dist = raw["Distance"].diff().to_numpy()[1:]  # cumulative Distance -> steps
    vmd = raw["velocity_md"].to_numpy()[1:]
    # The published column is 10 x (Distance step / elapsed days): it is in m per 10 days
    # (or dm/day), not m/day. Checked to 1e-3 relative on every row:
    np.testing.assert_allclose(vmd / (step_dist / v.dt_days.to_numpy()), 10.0, rtol=1e-3)
    # "Consistent" rows: the cumulative Distance step equals the 3D step of the cm-rounded
    # coordinates within 1 cm. There our series equals velocity_md / 10 within 1 cm / dt.
    consistent = np.abs(v.d3d_m.to_numpy() - step_dist) <= 0.01
    assert consistent.sum() >= 85
    err = np.abs(v.v_m_per_day.to_numpy() - vmd / 10.0)[consistent]
    assert np.all(err <= 0.01 / v.dt_days.to_numpy()[consistent] + 1e-9)
    assert np.median(err) < 2e-4
    # the same file read with X taken as easting is refused as swapped axes
    with pytest.raises(InputError, match=r"Fixed_GPS.csv.*swapped"):
        read_survey(
            path,
            crs="EPSG:2056",
            columns={**cols, "E": "X", "N": "Y"},
            time_format="%d/%m/%Y %H:%M",
        )
