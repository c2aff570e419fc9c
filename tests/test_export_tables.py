"""CSV tables: stable validation column order, ISO 8601 offsets, zone interval summary."""

import pandas as pd
import pytest

from timelapse_velocity.export.tables import (
    VALIDATION_COLUMNS,
    write_csv,
    write_validation_csv,
    zone_weekly_summary,
)

TZ = "Europe/Zurich"


def test_validation_csv_order_and_times(tmp_path):
    val = pd.DataFrame(
        {
            "extra": [1.0, 2.0],
            "v_img_m_per_day": [0.1, 0.05],
            "point_id": ["P1", "MAE"],
            "source": ["gnss", ""],
            "first": [pd.Timestamp("2022-06-06 12:00", tz=TZ), pd.NaT],
            "last": [pd.Timestamp("2022-10-17 12:00", tz=TZ), pd.NaT],
            "diff_total_m": [0.04, 0.04],
        }
    )
    p = write_validation_csv(tmp_path / "validation.csv", val)
    lines = p.read_text().splitlines()
    assert lines[0].split(",") == list(VALIDATION_COLUMNS) + ["extra"]
    back = pd.read_csv(p)
    assert back.loc[0, "first"] == "2022-06-06T12:00:00+02:00"
    assert back.loc[0, "last"] == "2022-10-17T12:00:00+02:00"
    assert pd.isna(back.loc[1, "first"]) and back.loc[1, "point_id"] == "MAE"
    assert back.loc[0, "v_img_m_per_day"] == pytest.approx(0.1)


def test_write_csv_rejects_naive_times(tmp_path):
    df = pd.DataFrame({"t": [pd.Timestamp("2022-06-06 12:00")]})
    with pytest.raises(ValueError, match="'t'"):
        write_csv(tmp_path / "x.csv", df)
    assert not (tmp_path / "x.csv").exists()


def test_zone_weekly_summary_numbers():
    t0, t1, t2 = pd.date_range("2022-06-06 12:00", periods=3, freq="7D", tz=TZ)
    rows = []
    for v in (1.0, 2.0, 3.0, 4.0, 100.0):
        rows.append(
            dict(
                zone="moving",
                t_start=t0,
                t_end=t1,
                v3d_m_per_day=v,
                above_lod=True,
                outlier=(v == 100.0),
            )
        )
    for v in (0.01, 0.03):
        rows.append(
            dict(
                zone="stable", t_start=t0, t_end=t1, v3d_m_per_day=v, above_lod=False, outlier=False
            )
        )
    rows.append(
        dict(zone="moving", t_start=t1, t_end=t2, v3d_m_per_day=0.5, above_lod=False, outlier=False)
    )
    s = zone_weekly_summary(pd.DataFrame(rows))
    assert list(s.zone) == ["moving", "moving", "stable"]
    m = s.iloc[0]
    assert m.n == 4 and m.median_m_per_day == pytest.approx(2.5)
    assert m.mean_m_per_day == pytest.approx(2.5)
    assert m.p25_m_per_day == pytest.approx(1.75) and m.p75_m_per_day == pytest.approx(3.25)
    assert m.dt_days == pytest.approx(7.0) and m.n_above_lod == 4
    assert s.iloc[2].median_m_per_day == pytest.approx(0.02)
    assert s.iloc[1].interval == "2022-06-13T12:00:00+02:00/2022-06-20T12:00:00+02:00"


def test_empty_validation_gives_header_only(tmp_path):
    p = write_validation_csv(tmp_path / "validation.csv", pd.DataFrame())
    assert p.read_text().strip().split(",") == list(VALIDATION_COLUMNS)
