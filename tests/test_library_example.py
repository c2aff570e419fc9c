"""examples/library_example.py (the tested version of docs/library.md) on the sample scene:
its moving-zone velocities against the scene's truth at the same points."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from scene_utils import SAMPLE, requires_sample

pytestmark = [pytest.mark.slow, requires_sample]
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "library_example.py"


@pytest.fixture(scope="module")
def result():
    spec = importlib.util.spec_from_file_location("library_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main(SAMPLE)


def test_resection_and_tracking(result):
    assert result["resection_rmse_px"] <= 1.5  # measured 0.81 (0.3 px noise)
    assert result["n_grid"] >= 1900  # 2000 asked, measured 1995


@pytest.mark.parametrize("zones", ["polygons", "raster"])
def test_moving_zone_median_matches_the_truth(result, zones):
    r = result[zones]
    print(zones, r)
    assert r["n"] >= 10000  # measured 13609 / 13580
    # measured -1.6 % and 0.014 m/day for both (truth median 0.144 m/day)
    assert abs(r["median_m_per_day"] / r["truth_m_per_day"] - 1) <= 0.06
    assert r["median_abs_error_m_per_day"] <= 0.025
    assert 0 < r["lod_m_per_day"] <= 0.06  # measured 0.039 / 0.023


def test_survey_points_zoned_by_their_ids(result):
    r = result["point ids"]
    print(r)
    # 6 moving points x 20 intervals, less the invalid ones: measured 119
    assert 100 <= r["n"] <= 120
    assert r["median_abs_error_m_per_day"] <= 0.04  # measured 0.0225
    assert 0 < r["lod_m_per_day"] <= 0.03  # 2 stable points, measured 0.018
