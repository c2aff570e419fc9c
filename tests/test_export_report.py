"""Figures render to PNG; report.html / report.md carry the key numbers and embed figures."""

import geopandas as gpd
import numpy as np
import pandas as pd
import pytest
import shapely
from PIL import Image

from timelapse_velocity.export import figures
from timelapse_velocity.export.report import write_report

TZ = "Europe/Zurich"


def velocities():
    rng = np.random.default_rng(1)
    times = pd.date_range("2022-06-06 12:00", periods=4, freq="7D", tz=TZ)
    rows = []
    for tid in range(30):
        zone = "moving" if tid < 20 else "stable"
        for a, b in zip(times[:-1], times[1:]):
            v = (0.1 if zone == "moving" else 0.002) * (1 + 0.2 * rng.standard_normal())
            rows.append(
                dict(
                    batch=0,
                    track_id=tid,
                    t_start=a,
                    t_end=b,
                    E=2629000.0 + tid,
                    N=1105000.0 + (tid % 5),
                    H=2500.0,
                    dx_m=0.1,
                    dy_m=0.0,
                    dz_m=0.0,
                    v3d_m_per_day=abs(v),
                    zone=zone,
                    above_lod=zone == "moving",
                    outlier=False,
                )
            )
    return pd.DataFrame(rows)


def _map(tmp_path, v):
    zones = gpd.GeoDataFrame(
        {"zone": ["moving"]},
        geometry=[shapely.box(2628999, 1104999, 2629020, 1105005)],
        crs="EPSG:2056",
    )
    hill = np.random.default_rng(0).random((20, 40))
    return figures.velocity_map(
        tmp_path / "map.png",
        v,
        zones=zones,
        background=(hill, (2628990, 2629040, 1104990, 1105010)),
    )


def _timeseries(tmp_path, v):
    survey = pd.DataFrame(
        dict(
            point_id=["P1"],
            t_start=[v.t_start.iloc[0]],
            t_end=[v.t_end.iloc[0]],
            v_m_per_day=[0.11],
        )
    )
    return figures.velocity_timeseries(tmp_path / "ts.png", v, survey_series=survey)


def _distributions(tmp_path, v):
    return figures.stable_vs_moving(
        tmp_path / "dist.png", v, pd.DataFrame(dict(zone=["stable"], lod_m_per_day=[0.004]))
    )


def _quicklook(tmp_path, v):
    tracks = pd.DataFrame(
        dict(track_id=[1, 1, 2, 2], frame=[0, 1, 0, 1], x=[10.0, 15, 40, 42], y=[10.0, 12, 30, 20])
    )
    return figures.track_quicklook(tmp_path / "ql.png", np.zeros((60, 80, 3), np.uint8), tracks)


@pytest.mark.parametrize("make", [_map, _timeseries, _distributions, _quicklook])
def test_figure_writes_png(tmp_path, make):
    p = make(tmp_path, velocities())
    with Image.open(p) as im:
        assert im.format == "PNG" and im.size[0] > 200 and im.size[1] > 100


def test_report_contains_key_numbers(tmp_path):
    fig = figures.stable_vs_moving(tmp_path / "figs" / "dist.png", velocities())
    lod = pd.DataFrame(dict(zone=["stable"], interval=["all"], lod_m_per_day=[0.0042]))
    summary = {
        "registration_rmse_px": 0.8734,
        "n_inliers": 412,
        "lod_m_per_day": {"stable": 0.0042},
        "median_velocity_m_per_day": {"moving": 0.1012, "stable": 0.0019},
        "validation_mae_m": 0.0567,
        "skipped_frames": [{"path": "m220612120000.jpg", "reason": "unreadable JPEG"}],
        "crs_operations": ["EPSG:21781 -> EPSG:2056 via CHENyx06 (grid used)"],
    }
    p = write_report(tmp_path, summary=summary, figures=[fig], tables={"LoD": lod})
    text = p.read_text()
    for s in (
        "0.8734",
        "412",
        "0.0042",
        "0.1012",
        "0.0567",
        "m220612120000.jpg",
        "unreadable JPEG",
        "CHENyx06",
        "data:image/png;base64,",
    ):
        assert s in text
    md = (tmp_path / "report.md").read_text()
    assert "0.8734" in md and "0.0567" in md and "](figs/dist.png)" in md
    assert "| zone | interval | lod_m_per_day |" in md


def test_report_written_time_honours_source_date_epoch(tmp_path, monkeypatch):
    """SOURCE_DATE_EPOCH fixes the "written" time of both reports (identical rebuilds)."""
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1656000000")  # 2022-06-23T16:00:00Z
    write_report(tmp_path, summary={"lod_m_per_day": 0.01}, figures=[], tables={})
    for name in ("report.md", "report.html"):
        assert "written 2022-06-23T16:00:00+00:00" in (tmp_path / name).read_text()
    monkeypatch.delenv("SOURCE_DATE_EPOCH")
    write_report(tmp_path, summary={"lod_m_per_day": 0.01}, figures=[], tables={})
    assert "written 2022-06-23" not in (tmp_path / "report.md").read_text()


def test_report_nested_summary_and_pipeline_keys(tmp_path):
    summary = {
        "registration_inliers": 77,
        "frames_skipped": [{"path": "a.jpg", "reason": "truncated"}],
        "stages": {"track": {"n_tracks": 1234}},
        "lod_rule": None,
    }
    p = write_report(tmp_path, summary=summary, figures=[tmp_path / "nope.png"], tables={})
    text = p.read_text()
    assert "Registration inliers" in text and "77" in text
    assert "a.jpg: truncated" in text and "1234" in text and "nope.png" in text
    assert "n_tracks: 1234" in (tmp_path / "report.md").read_text()
