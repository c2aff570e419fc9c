"""Survey tables as surveyors deliver them (issue 18): time forms, column names, axes.

Property tests (hypothesis) generate the forms and compare the parsed instants with the
truth exactly; garbage cells end in the table or in an InputError, never a traceback.
"""

from __future__ import annotations

import datetime as dt
import warnings
import zoneinfo

import numpy as np
import pandas as pd
import pytest
from conftest import REAL  # tests/ is on sys.path
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from timelapse_velocity.errors import InputError
from timelapse_velocity.survey_io import write_survey_csv
from timelapse_velocity.survey_table import normalise_name, parse_times
from timelapse_velocity.validation import SurveyRowWarning, read_survey, validate

TZ = "Europe/Zurich"
ZONE = zoneinfo.ZoneInfo(TZ)
UTC = dt.UTC
FAST = settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)

instants = st.datetimes(min_value=dt.datetime(2000, 1, 1), max_value=dt.datetime(2035, 12, 31)).map(
    lambda d: d.replace(microsecond=d.microsecond // 1000 * 1000, tzinfo=UTC)
)
#: offsets in minutes, -12:00 .. +14:00 in quarter hours, or None for "Z"
offsets = st.one_of(st.none(), st.integers(-48, 56).map(lambda q: 15 * q))


def iso(instant: dt.datetime, offset_min, sep: str, frac: bool, colon: bool) -> str:
    """The instant written in the given offset (None: UTC with Z)."""
    off = dt.timedelta(minutes=offset_min or 0)
    local = instant.astimezone(dt.timezone(off)).replace(tzinfo=None)
    text = local.strftime(f"%Y-%m-%d{sep}%H:%M:%S")
    if frac:
        text += f".{local.microsecond // 1000:03d}"
    if offset_min is None:
        return text + "Z"
    sign = "+" if offset_min >= 0 else "-"
    h, m = divmod(abs(offset_min), 60)
    return text + f"{sign}{h:02d}{':' if colon else ''}{m:02d}"


@FAST
@given(
    st.lists(
        st.tuples(instants, offsets, st.sampled_from(["T", " "]), st.booleans()),
        min_size=1,
        max_size=12,
    ),
    st.booleans(),
)
def test_any_mix_of_offsets_and_z_gives_the_true_instants(rows, colon):
    truth = [r[0] if r[3] else r[0].replace(microsecond=0) for r in rows]
    text = pd.Series([iso(t, off, sep, frac, colon) for t, (_, off, sep, frac) in zip(truth, rows)])
    t, bad = parse_times(text, timezone=TZ)
    assert bad == {}
    assert str(t.dt.tz) == TZ
    got = [x.to_pydatetime() for x in t.dt.tz_convert("UTC")]
    assert got == truth


def local_status(naive: dt.datetime) -> str:
    a, b = naive.replace(tzinfo=ZONE, fold=0), naive.replace(tzinfo=ZONE, fold=1)
    if a.astimezone(UTC).astimezone(ZONE).replace(tzinfo=None) != naive:
        return "does not exist"
    return "occurs twice" if a.utcoffset() != b.utcoffset() else "ok"


def _dst_day(year: int, spring: bool) -> dt.datetime:
    """Midnight of the last Sunday of March (spring) or October: the EU DST change days."""
    last = dt.datetime(year, 3 if spring else 10, 31)
    return last - dt.timedelta(days=(last.weekday() + 1) % 7)


#: naive local times in the six hours after midnight of a DST change day
dst_hours = st.builds(
    lambda y, spring, minute: _dst_day(y, spring) + dt.timedelta(minutes=minute),
    st.integers(2001, 2030),
    st.booleans(),
    st.integers(0, 6 * 60 - 1),
)


@FAST
@given(
    st.lists(
        st.one_of(instants.map(lambda d: d.replace(tzinfo=None)), dst_hours), min_size=1, max_size=8
    )
)
def test_naive_local_times_follow_dst_and_bad_hours_are_named(naive):
    text = pd.Series([d.strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] for d in naive])
    status = [local_status(d) for d in naive]
    if all(s == "ok" for s in status):
        t, bad = parse_times(text, timezone=TZ)
        assert bad == {}
        expect = [d.replace(tzinfo=ZONE).astimezone(UTC) for d in naive]
        assert [x.to_pydatetime() for x in t.dt.tz_convert("UTC")] == expect
    else:
        first = next(i for i, s in enumerate(status) if s != "ok")
        with pytest.raises(
            InputError,
            match=rf"s\.csv \[validation\.timezone\]: column "
            rf"'Datum'.*row {first + 2} .*{status[first]}",
        ):
            parse_times(text, timezone=TZ, path="s.csv", column="Datum")


def test_dst_rules_named_in_the_error():
    for text, what in (
        ("2022-10-30 02:30", "occurs twice"),
        ("2022-03-27 02:30", "does not exist"),
    ):
        with pytest.raises(InputError, match=rf"row 3 '{text}' {what}.*offset"):
            parse_times(pd.Series(["2022-06-06 12:00", text]), timezone=TZ, path="a.csv")
    # the same hours with their offsets, or in UTC, are fine
    t, _ = parse_times(pd.Series(["2022-10-30 02:30+02:00", "2022-10-30 02:30+01:00"]), timezone=TZ)
    assert (t.iloc[1] - t.iloc[0]) == pd.Timedelta(hours=1)
    t, _ = parse_times(pd.Series(["2022-10-30 02:30"]), timezone="UTC")
    assert t.iloc[0] == pd.Timestamp("2022-10-30 02:30", tz="UTC")


@FAST
@given(
    st.lists(st.dates(dt.date(2000, 1, 1), dt.date(2035, 12, 31)), min_size=1, max_size=10),
    st.sampled_from([".", "/", "-"]),
    st.booleans(),
)
def test_day_first_dates_are_read_or_refused_as_ambiguous(dates, sep, given_flag):
    text = pd.Series([d.strftime(f"%d{sep}%m{sep}%Y") for d in dates])
    decidable = sep == "." or any(d.day > 12 for d in dates) or all(d.day == d.month for d in dates)
    if given_flag or decidable:
        t, bad = parse_times(text, timezone="UTC", dayfirst=True if given_flag else None)
        assert bad == {} and [x.date() for x in t] == dates
    else:
        with pytest.raises(
            InputError,
            match=r"\[validation\.dayfirst\].*day-first or "
            r"month-first",
        ):
            parse_times(text, timezone="UTC")


def test_iso_dates_stay_year_first_with_dayfirst():
    t, _ = parse_times(pd.Series(["2022-06-07", "2022-06-07T12:00"]), timezone="UTC", dayfirst=True)
    assert list(t.dt.day) == [7, 7] and list(t.dt.month) == [6, 6]


# ----------------------------------------------------------------------------- columns

SPELLINGS = {
    "point_id": ["Punkt", "ID", "name", "Point", "point_id", "PUNKTNR"],
    "E": ["E", "Easting", "east", "Rechtswert", "E [m]"],
    "N": ["N", "Northing", "NORTH", "Hochwert", "N (m)"],
    "H": ["H", "Z", "height", "Elevation", "alt", "Höhe", "H [m]"],
    "time": ["time", "DateTime", "timestamp", "Zeit", "Datum", "date"],
}


def _survey_frame(n=3):
    t = pd.date_range("2022-06-06 12:00", periods=n, freq="7D", tz=TZ)
    return pd.DataFrame(
        {
            "point_id": ["P1"] * n,
            "time": [x.isoformat() for x in t],
            "E": 2628000.0 + np.arange(n),
            "N": 1105000.0 - np.arange(n) * 0.5,
            "H": 2800.0 - np.arange(n) * 0.25,
        }
    ), t


@settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    st.fixed_dictionaries({k: st.sampled_from(v) for k, v in SPELLINGS.items()}),
    st.sampled_from([str, str.upper, str.lower, lambda s: f"  {s} "]),
    st.sampled_from([",", ";", "\t"]),
)
def test_column_names_found_without_case_and_by_synonym(tmp_path_factory, names, case, sep):
    df, t = _survey_frame()
    path = tmp_path_factory.mktemp("names") / "s.csv"
    df.rename(columns={k: case(v) for k, v in names.items()}).to_csv(path, sep=sep, index=False)
    s = read_survey(path, crs="EPSG:2056")
    assert s["point_id"].tolist() == ["P1"] * 3
    assert (s["time"] == t).all()
    np.testing.assert_array_equal(s["E"], df["E"])
    np.testing.assert_array_equal(s["H"], df["H"])


def test_normalised_names():
    assert normalise_name(" Velocity (m/d) ") == "velocity"
    assert normalise_name("TIME GPS") == "timegps"
    assert normalise_name("Höhe [m]") == "höhe"


def test_date_and_time_columns_are_joined(tmp_path):
    p = tmp_path / "gnss.csv"
    p.write_text(
        "DATE,TIME GPS,Y,X,H\n02/07/2020,12:08:13,2628000,1105000,2800\n"
        "14/07/2020,06:30,2628001,1105000,2800\n"
    )
    s = read_survey(p, crs="EPSG:2056", timezone="UTC")
    assert s["time"].tolist() == [
        pd.Timestamp("2020-07-02 12:08:13", tz="UTC"),
        pd.Timestamp("2020-07-14 06:30", tz="UTC"),
    ]
    # Swiss X/Y: Y is the easting; detected from the LV95 bounds
    assert s["E"].iloc[0] == 2628000 and s["N"].iloc[0] == 1105000


@pytest.mark.parametrize("x, y", [(1105000, 2628000), (2628000, 1105000)])
def test_xy_columns_assigned_by_the_crs_bounds(tmp_path, x, y):
    p = tmp_path / "xy.csv"
    p.write_text(f"X,Y,Z,time\n{x},{y},2800,2022-06-06T12:00Z\n")
    s = read_survey(p, crs="EPSG:2056")
    assert (s["E"].iloc[0], s["N"].iloc[0]) == (2628000, 1105000)


def test_swapped_named_axes_say_how_to_fix(tmp_path):
    p = tmp_path / "sw.csv"
    p.write_text("Punkt,Datum,Easting,Northing,Höhe\nA,06.06.2022,1105000,2628000,2800\n")
    with pytest.raises(
        InputError,
        match=r"sw\.csv \[validation\.columns\.E\]: easting/"
        r"northing look swapped.*columns = \{ E = "
        r"\"Northing\", N = \"Easting\" \}",
    ):
        read_survey(p, crs="EPSG:2056")


def test_missing_column_names_the_file_and_the_key(tmp_path):
    p = tmp_path / "v.csv"
    p.write_text("DATE,velocity_md\n06.06.2022,0.1\n")
    with pytest.raises(
        InputError,
        match=r"v\.csv \[validation\.columns\.E\]: no column for "
        r"'E'.*columns = \{ E =",
    ):
        read_survey(p, crs="EPSG:2056")


# ----------------------------------------------------------------------------- garbage

cells = st.one_of(
    st.text(max_size=12),
    st.sampled_from(
        [
            "",
            "nan",
            "NaT",
            "1e400",
            "-",
            "2022-13-45",
            "24:61",
            "2022-06-06",
            "12:00",
            "06/07/2022",
            "1,5",
            "+02:00",
            "Z",
            "\u00a0",
        ]
    ),
)


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    st.lists(
        st.tuples(st.integers(0, 2), st.sampled_from(["point_id", "time", "E", "N", "H"]), cells),
        max_size=8,
    ),
    st.sampled_from([",", ";"]),
)
def test_garbage_cells_end_in_a_table_or_an_input_error(tmp_path_factory, edits, sep):
    df, _ = _survey_frame()
    df = df.astype(object)
    for row, col, value in edits:
        df.loc[row, col] = value
    path = tmp_path_factory.mktemp("garbage") / "g.csv"
    df.to_csv(path, sep=sep, index=False)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SurveyRowWarning)
            s = read_survey(path, crs="EPSG:2056")
    except InputError as exc:
        assert "g.csv" in str(exc)
        return
    assert 1 <= len(s) <= 3 and np.isfinite(s[["E", "N", "H"]].to_numpy()).all()
    assert s["time"].notna().all()


#: fragments of date-times, glued at random into time-like garbage
FRAGMENTS = [
    "2022",
    "-06",
    "-07",
    "06",
    ".",
    "/",
    "-",
    "T",
    " ",
    "12",
    ":00",
    ":30",
    ".5",
    "Z",
    "+02:00",
    "-0130",
    "+01",
    "UTC",
    "CEST",
    "24",
    "99",
    "0001",
    "9999",
    "[",
    "Europe/Zurich",
    "]",
    "am",
    "pm",
    ",",
]


@settings(max_examples=80, deadline=None)
@given(
    st.lists(st.lists(st.sampled_from(FRAGMENTS), max_size=9).map("".join), min_size=1, max_size=6),
    st.sampled_from([None, True, False]),
    st.sampled_from([TZ, "UTC", "America/New_York"]),
)
def test_time_like_garbage_gives_times_reasons_or_an_input_error(cells, dayfirst, tz):
    try:
        t, bad = parse_times(pd.Series(cells), timezone=tz, dayfirst=dayfirst, path="t.csv")
    except InputError as exc:
        assert str(exc).startswith("t.csv [validation.")
        return
    assert str(t.dt.tz) == tz and len(t) == len(cells)
    assert set(bad) == set(np.flatnonzero(t.isna().to_numpy()))


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.binary(max_size=200))
def test_any_file_content_ends_in_a_table_or_an_input_error(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("bytes") / "b.csv"
    path.write_bytes(b"point_id,time,E,N,H\n" + data)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SurveyRowWarning)
            read_survey(path, crs="EPSG:2056")
    except InputError as exc:
        assert "b.csv" in str(exc)


# ----------------------------------------------------------------------------- acceptance


def _trajectories(survey: pd.DataFrame) -> pd.DataFrame:
    """Image trajectories: the survey positions shifted and scaled, at the survey times."""
    return survey.assign(E=survey["E"] * 1.0 + 0.05, N=survey["N"] - 0.02, H=survey["H"] + 0.01)[
        ["point_id", "time", "E", "N", "H"]
    ]


@settings(
    max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.lists(offsets, min_size=8, max_size=8))
def test_mixed_offsets_give_the_same_validation_as_one_offset(tmp_path_factory, offs):
    """The acceptance test of issue 18 at the validate level: the sample survey's instants
    written in +02:00, and the same instants in a mix of +02:00, +01:00, Z and others."""
    t = pd.date_range("2022-06-09 14:48", periods=8, freq="20D", tz=TZ)  # crosses DST end
    rows = []
    for pid, e0 in (("TS01", 2628639.475), ("TS02", 2628691.477)):
        for k, tk in enumerate(t):
            rows.append((pid, tk, e0 - 0.06 * k, 1104714.73 - 0.07 * k, 2837.03 - 0.08 * k))
    truth = pd.DataFrame(rows, columns=["point_id", "time", "E", "N", "H"])
    d = tmp_path_factory.mktemp("mixed")
    one = truth.assign(
        time=[iso(x.to_pydatetime().astimezone(UTC), 120, "T", True, True) for x in truth["time"]]
    )
    mix = truth.assign(
        time=[
            iso(x.to_pydatetime().astimezone(UTC), offs[i % 8], "T", True, True)
            for i, x in enumerate(truth["time"])
        ]
    )
    one.to_csv(d / "one.csv", index=False)
    mix.to_csv(d / "mix.csv", index=False)
    s1, s2 = (read_survey(d / n, crs="EPSG:2056") for n in ("one.csv", "mix.csv"))
    pd.testing.assert_frame_equal(s1.drop(columns="source"), s2.drop(columns="source"))
    img = _trajectories(s1)
    v1 = validate(s1, img, lod_m_per_day=0.01)
    v2 = validate(s2, img, lod_m_per_day=0.01)
    pd.testing.assert_frame_equal(v1.drop(columns="source"), v2.drop(columns="source"))
    assert v1["n_epochs"].iloc[0] == 8


def test_write_survey_csv_takes_mixed_offsets(tmp_path):
    rows = pd.DataFrame(
        {
            "point_id": ["A", "A", "A"],
            "time": [
                "2020-07-02T12:08:13.432+02:00",
                "2020-11-04T13:53:23.705+01:00",
                "2020-11-05T10:00:00Z",
            ],
            "E": [2628000.0] * 3,
            "N": [1105000.0] * 3,
            "H": [2800.0] * 3,
        }
    )
    p = write_survey_csv(tmp_path / "s.csv", rows, crs="EPSG:2056", project_crs="EPSG:2056")
    s = read_survey(p, crs="EPSG:2056")
    assert s["time"].dt.tz_convert("UTC").tolist() == [
        pd.Timestamp("2020-07-02T10:08:13.432Z"),
        pd.Timestamp("2020-11-04T12:53:23.705Z"),
        pd.Timestamp("2020-11-05T10:00:00Z"),
    ]


@pytest.mark.real
@pytest.mark.skipif(not (REAL / "Fixed_GPS.csv").exists(), reason=f"real data {REAL} absent")
def test_real_gnss_table_reads_without_any_mapping():
    """The published GNSS table (DATE dd/mm/yyyy, TIME GPS, X = northing, Y = easting) needs
    no column mapping, time format or dayfirst any more: same result as the mapped read."""
    path = REAL / "Fixed_GPS.csv"
    mapped = read_survey(
        path,
        crs="EPSG:2056",
        timezone="UTC",
        time_format="%d/%m/%Y %H:%M",
        columns={"time": ["DATE", "TIME GPS"], "E": "Y", "N": "X", "H": "H"},
    )
    plain = read_survey(path, crs="EPSG:2056", timezone="UTC")
    pd.testing.assert_frame_equal(mapped, plain)
    assert len(plain) == 98
