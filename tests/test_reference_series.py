"""Velocity-only reference series (issue 18): reading and the interval matching rule."""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest
from conftest import REAL  # tests/ is on sys.path
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from timelapse_velocity.errors import InputError
from timelapse_velocity.reference_series import (
    ReferenceRowWarning,
    Selection,
    compare_reference,
    read_reference_series,
)

TZ = "Europe/Zurich"


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_theodolite_summary_date_and_velocity(tmp_path):
    """``DATE, velocity_md``: each velocity holds for the interval since the previous row."""
    p = write(
        tmp_path, "theo.csv", "DATE;velocity_md\n09.06.2022;\n01.07.2022;1,5\n20.07.2022;2.0\n"
    )
    s = read_reference_series(p, units="cm/day", timezone=TZ)
    assert s["series"].tolist() == ["theo", "theo"]
    assert s["t_start"].tolist() == [
        pd.Timestamp("2022-06-09", tz=TZ),
        pd.Timestamp("2022-07-01", tz=TZ),
    ]
    assert s["t_end"].iloc[1] == pd.Timestamp("2022-07-20", tz=TZ)
    np.testing.assert_allclose(s["v_ref_m_per_day"], [0.015, 0.020])
    np.testing.assert_allclose(s["dt_days"], [22.0, 19.0])


def test_intervals_points_and_zones(tmp_path):
    p = write(
        tmp_path,
        "r.csv",
        "Punkt,von,bis,Geschwindigkeit (m/d),zone\n"
        "A,2022-06-06T12:00+02:00,2022-06-20T12:00Z,0.1,moving\n"
        "B,2022-06-06 12:00,2022-06-20 12:00,0.0,stable\n",
    )
    s = read_reference_series(p, timezone=TZ)
    assert s["series"].tolist() == ["A", "B"] and s["zone"].tolist() == ["moving", "stable"]
    np.testing.assert_allclose(s["dt_days"], [14 + 2 / 24, 14.0])


def test_bad_rows_and_missing_columns_name_the_file_and_key(tmp_path):
    p = write(
        tmp_path, "r.csv", "date,v\n2022-06-06,0.1\nnever,0.2\n2022-06-20,abc\n2022-06-27,0.3\n"
    )
    with pytest.warns(
        ReferenceRowWarning,
        match=r"r\.csv: 2 reference rows dropped: row 3: "
        r"date: unparseable time 'never'; row 4: "
        r"non-numeric v 'abc'",
    ):
        s = read_reference_series(p, timezone=TZ)
    assert len(s) == 1 and s["v_ref_m_per_day"].iloc[0] == 0.3
    q = write(tmp_path, "q.csv", "date,distance\n2022-06-06,0.1\n")
    with pytest.raises(
        InputError,
        match=r"q\.csv \[validation\.reference\[0\]\.columns\."
        r"velocity\]: no column for 'velocity'",
    ):
        read_reference_series(q, key="validation.reference[0]")
    q = write(tmp_path, "n.csv", "velocity\n0.1\n")
    with pytest.raises(InputError, match=r"n\.csv \[validation\.reference\.columns\.time\]"):
        read_reference_series(q)
    q = write(tmp_path, "one.csv", "date,velocity\n2022-06-06,0.1\n")
    with pytest.raises(InputError, match=r"one\.csv.*at least two rows"):
        read_reference_series(q)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    st.lists(st.tuples(st.text(max_size=10), st.text(max_size=6)), max_size=5),
    st.sampled_from(["date,velocity", "t_start,t_end,v", "DATE,TIME,velocity_md", "x,y"]),
)
def test_garbage_ends_in_a_series_or_an_input_error(tmp_path_factory, cells, header):
    path = tmp_path_factory.mktemp("ref") / "g.csv"
    n = header.count(",") + 1
    df = pd.DataFrame([(list(c) * n)[:n] for c in cells], columns=header.split(","))
    df.to_csv(path, index=False)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ReferenceRowWarning)
            s = read_reference_series(path, timezone=TZ)
    except InputError as exc:
        assert "g.csv" in str(exc)
        return
    assert (s["dt_days"] > 0).all() and np.isfinite(s["v_ref_m_per_day"]).all()


@pytest.mark.real
@pytest.mark.skipif(not (REAL / "Fixed_GPS.csv").exists(), reason=f"real data {REAL} absent")
def test_real_gnss_summary_reads_as_a_velocity_series():
    """The published GNSS table read as a velocity-only series (DATE + TIME GPS joined,
    velocity_md found by name; its values are in m per 10 days, see test_validation)."""
    s = read_reference_series(REAL / "Fixed_GPS.csv", timezone="UTC", dayfirst=True)
    raw = pd.read_csv(REAL / "Fixed_GPS.csv", encoding="utf-8-sig")
    assert len(s) == len(raw) - 1
    np.testing.assert_allclose(s["v_ref_m_per_day"], raw["velocity_md"].to_numpy()[1:])
    assert (
        s["t_end"].dt.tz_convert("UTC").dt.strftime("%H:%M").iloc[:3]
        == raw["TIME GPS"].str.slice(0, 5).iloc[1:4].to_numpy()
    ).all()


# ----------------------------------------------------------------------------- comparison


def image_velocities():
    """Weekly image intervals; moving tracks at 0.1, 0.2, 0.3 m/day (median), a stable zone,
    and one track 100 m away."""
    t = pd.date_range("2022-06-06 12:00", periods=4, freq="7D", tz=TZ)
    rows = []

    def row(k, zone, east, v3d, vh, outlier=False):
        rows.append(
            dict(
                kind="grid",
                zone=zone,
                t_start=t[k],
                t_end=t[k + 1],
                E=east,
                N=1105000.0,
                v3d_m_per_day=v3d,
                vh_m_per_day=vh,
                outlier=outlier,
            )
        )

    for k, v in enumerate([0.1, 0.2, 0.3]):
        for j, dv in enumerate([-0.01, 0.0, 0.05]):
            row(k, "moving", 2628000.0 + j, v + dv, (v + dv) * 0.8)
        row(k, "moving", 2628000.0, 9.0, 9.0, outlier=True)
        row(k, "stable", 2628100.0, 0.002, 0.001)
    return pd.DataFrame(rows), t


def test_overlap_weighted_nearest_and_none():
    vel, t = image_velocities()
    day = pd.Timedelta(days=1)
    ref = pd.DataFrame(
        {
            "series": ["S"] * 4,
            "zone": [None] * 4,
            "t_start": [t[0], t[0] + 3.5 * day, t[3] + 1 * day, t[3] + 30 * day],
            "t_end": [t[1], t[2], t[3] + 2 * day, t[3] + 31 * day],
            "v_ref_m_per_day": [0.1, 0.15, 0.3, 0.3],
        }
    )
    ref["dt_days"] = (ref["t_end"] - ref["t_start"]).dt.total_seconds() / 86400
    c = compare_reference(ref, vel, selection=Selection(zone="moving"), tolerance_days=5.0)
    # 1: exactly image interval 1; 2: 3.5 days of interval 1 and 7 of interval 2
    np.testing.assert_allclose(c["v_img_m_per_day"].iloc[:2], [0.1, (3.5 * 0.1 + 7 * 0.2) / 10.5])
    assert c["match"].tolist() == ["overlap", "overlap", "nearest", "none"]
    np.testing.assert_allclose(c["coverage"].iloc[:2], [1.0, 1.0])
    np.testing.assert_allclose(
        c["diff_m_per_day"].iloc[:2], [0.0, (3.5 * 0.1 + 7 * 0.2) / 10.5 - 0.15]
    )
    # 3: after the last image interval, its mid-time 5 days from the reference's -> nearest
    assert c["v_img_m_per_day"].iloc[2] == pytest.approx(0.3)
    assert np.isnan(c["v_img_m_per_day"].iloc[3]) and "within 5.0 days" in c["note"].iloc[3]
    assert c["n_tracks"].iloc[0] == 3 and c["v_img_p75_m_per_day"].iloc[0] == pytest.approx(0.125)
    h = compare_reference(
        ref.iloc[:1], vel, selection=Selection(zone="moving"), component="horizontal"
    )
    assert h["v_img_m_per_day"].iloc[0] == pytest.approx(0.08)


def test_selection_by_position_and_by_the_zone_column():
    vel, t = image_velocities()
    ref = pd.DataFrame(
        {
            "series": ["P", "Z"],
            "zone": [None, "stable"],
            "t_start": [t[0], t[0]],
            "t_end": [t[1], t[1]],
            "v_ref_m_per_day": [0.1, 0.0],
            "dt_days": [7.0, 7.0],
        }
    )
    c = compare_reference(
        ref.iloc[:1], vel, selection=Selection(position=(2628000.0, 1105000.0), radius_m=1.5)
    )
    assert c["n_tracks"].iloc[0] == 2 and c["v_img_m_per_day"].iloc[0] == pytest.approx(0.095)
    assert c["selection"].iloc[0].startswith("within 1.5 m of E 2628000.0")
    c = compare_reference(ref.iloc[1:], vel)
    assert c["v_img_m_per_day"].iloc[0] == pytest.approx(0.002)
    with pytest.raises(
        InputError,
        match=r"r\.csv \[validation\.reference\[1\]\.zone\]: the "
        r"reference series names no zone",
    ):
        compare_reference(ref.iloc[:1], vel, path="r.csv", key="validation.reference[1]")


# ----------------------------------------------------------------------------- config


def test_project_toml_reference_tables(tmp_path):
    from test_config import FULL  # tests/ is on sys.path
    from test_config import write as write_toml

    from timelapse_velocity.config import load_project
    from timelapse_velocity.errors import ConfigError

    (tmp_path / "images").mkdir()
    for name in ("uav_2023.laz", "points.csv", "zones.gpkg", "survey.csv", "theo.csv"):
        (tmp_path / name).write_bytes(b"x")
    ref = (
        '\n[[validation.reference]]\npath = "theo.csv"\nzone = "moving"\nunits = "cm/day"\n'
        'columns = { time = "DATE", velocity = "v" }\ndayfirst = true\n'
        '\n[[validation.reference]]\npath = "theo.csv"\nposition = [2628600.0, 1104700.0]\n'
        'component = "horizontal"\n'
    )
    p = load_project(write_toml(tmp_path, FULL + ref))
    a, b = p.validation.reference
    assert (a.path.name, a.zone, a.units, a.dayfirst, a.radius_m) == (
        "theo.csv",
        "moving",
        "cm/day",
        True,
        20.0,
    )
    assert a.columns == {"time": "DATE", "velocity": "v"}
    assert b.position == (2628600.0, 1104700.0) and b.component == "horizontal"
    assert b.dayfirst is None and p.validation.dayfirst is None
    for bad, key, words in (
        ('units = "cm/day"', "units", "expected one of"),
        ('zone = "moving"', "position", "zone or position, not both"),
        ("dayfirst = true", "dayfirst", "expected true or false"),
        ('units = "cm/day"', "unit", "unknown key"),
    ):
        new = {
            "position": 'zone = "moving"\nposition = [1.0, 2.0]',
            "dayfirst": 'dayfirst = "yes"',
            "unit": 'unit = "cm/day"',
        }.get(key, 'units = "m/s"')
        with pytest.raises(
            ConfigError,
            match=rf"\[validation\.reference\[0\]\.{key}\]: "
            rf".*{words}",
        ):
            load_project(write_toml(tmp_path, FULL + ref.replace(bad, new, 1)))
