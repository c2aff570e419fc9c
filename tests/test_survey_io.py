"""survey_io: a survey table chosen at run time -> normalised CSV + project copy."""

import os
import time

import numpy as np
import pandas as pd
import pytest

from timelapse_velocity.config import load_project
from timelapse_velocity.errors import InputError
from timelapse_velocity.survey_io import project_with_survey, write_survey_csv
from timelapse_velocity.validation import read_survey


def rows_lv03():
    return pd.DataFrame(
        {
            "point_id": ["TS01", "TS01", " TS02"],
            "time": [
                "2022-06-09T14:48:00+02:00",
                pd.Timestamp("2022-07-01 13:34", tz="Europe/Zurich"),
                "2022-06-09 15:00",
            ],
            "E": [628639.475, 628638.1217, 628700.0],
            "N": [104714.7302, 104713.1758, 104750.0],
            "H": [2837.0307, 2835.3259, 2850.0],
        }
    )


def test_csv_in_project_crs_reads_back(tmp_path):
    path = write_survey_csv(
        tmp_path / "s.csv",
        rows_lv03(),
        crs="EPSG:21781",
        project_crs="EPSG:2056",
        source="TS",
        timezone="Europe/Zurich",
    )
    df = pd.read_csv(path)
    assert list(df.columns) == ["point_id", "time", "E", "N", "H", "source"]
    # LV03 -> LV95 is ~ +2 000 000 / +1 000 000 m (CHENyx06: within ~1 m of the plain shift)
    assert np.allclose(df["E"] - rows_lv03()["E"], 2_000_000, atol=1.5)
    assert np.allclose(df["N"] - rows_lv03()["N"], 1_000_000, atol=1.5)
    assert np.allclose(df["H"], rows_lv03()["H"], atol=1e-4)
    assert list(df["point_id"]) == ["TS01", "TS01", "TS02"] and set(df["source"]) == {"TS"}
    assert df["time"].str.endswith("+02:00").all()
    s = read_survey(path, crs="EPSG:2056", project_crs="EPSG:2056", timezone="UTC")
    assert s["time"].iloc[0] == pd.Timestamp("2022-06-09T12:48:00Z")
    assert s["time"].iloc[1] == pd.Timestamp("2022-07-01T11:34:00Z")
    assert s["time"].iloc[2] == pd.Timestamp("2022-06-09T13:00:00Z")  # naive -> Zurich


def test_unchanged_table_is_not_rewritten(tmp_path):
    p = write_survey_csv(tmp_path / "s.csv", rows_lv03(), crs="EPSG:21781", project_crs="EPSG:2056")
    old = os.stat(p).st_mtime_ns
    time.sleep(0.01)
    write_survey_csv(p, rows_lv03(), crs="EPSG:21781", project_crs="EPSG:2056")
    assert os.stat(p).st_mtime_ns == old


def test_bad_tables_name_what_is_wrong(tmp_path):
    with pytest.raises(InputError, match="lacks column"):
        write_survey_csv(
            tmp_path / "s.csv",
            rows_lv03().drop(columns="H"),
            crs="EPSG:2056",
            project_crs="EPSG:2056",
        )
    bad = rows_lv03().assign(H=[1.0, None, 2.0])
    with pytest.raises(InputError, match=r"rows \[2\]"):
        write_survey_csv(tmp_path / "s.csv", bad, crs="EPSG:2056", project_crs="EPSG:2056")
    bad = rows_lv03().assign(time=["09.06.2022 14:48", "x", "2022-06-09"])
    with pytest.raises(InputError, match=r"rows \[1, 2\] have no readable time"):
        write_survey_csv(
            tmp_path / "s.csv",
            bad,
            crs="EPSG:2056",
            project_crs="EPSG:2056",
            time_format="%Y-%m-%d",
        )
    with pytest.raises(InputError, match="unknown time zone 'Mars/Olympus'"):
        write_survey_csv(
            tmp_path / "s.csv",
            rows_lv03(),
            crs="EPSG:2056",
            project_crs="EPSG:2056",
            timezone="Mars/Olympus",
        )


def test_project_with_survey_replaces_validation(sample_dir, tmp_path):
    project = load_project(sample_dir / "project.toml", check_files=False)
    p2 = project_with_survey(project, tmp_path / "s.csv")
    v = p2.validation
    assert v.path == tmp_path / "s.csv" and v.crs == project.project.crs
    assert v.extra == () and v.columns == {} and v.timezone is None
    assert project.validation.extra  # the original is untouched
