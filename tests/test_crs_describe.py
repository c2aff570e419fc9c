"""crs.describe_transforms: what each input CRS -> project CRS operation is, for the report."""

import warnings

import pytest

from timelapse_velocity import crs

needs_grid = pytest.mark.skipif(
    crs.ensure_swiss_grids() is None, reason="CHENyx06 grid not installed (Debian proj-data)"
)


@needs_grid
def test_describe_grid_identity_and_other_transform():
    d = crs.describe_transforms(
        ["EPSG:21781", "EPSG:2056", None, "EPSG:21781", "EPSG:4326"], "EPSG:2056"
    )
    assert [x["src"] for x in d] == ["EPSG:21781", "EPSG:2056", "EPSG:4326"]
    lv03, same, wgs = d
    assert lv03["operation"] == "grid" and lv03["used_grid"] and not lv03["fallback"]
    assert any("CHENyx06" in g for g in lv03["grids"])
    assert lv03["accuracy_m"] == pytest.approx(0.2)  # PROJ's figure for the grid path
    assert "CH1903 to CH1903+" in lv03["description"]
    assert len(same) == 8 and (same["src"], same["dst"]) == ("EPSG:2056", "EPSG:2056")
    assert same["operation"] == "identity" and same["description"] == "identity (same CRS)"
    assert same["accuracy_m"] == 0.0 and same["grids"] == []
    assert same["used_grid"] is False and same["fallback"] is False
    assert wgs["operation"] == "transform" and wgs["accuracy_m"] == pytest.approx(1.0)


@needs_grid
def test_describe_fallback_is_reported_with_about_1_m():
    with crs.hidden_swiss_grids():
        with pytest.warns(crs.GridFallbackWarning, match=r"about 1 m"):
            (d,) = crs.describe_transforms(["EPSG:21781"], "EPSG:2056")
    assert d["operation"] == "fallback" and d["fallback"] and not d["used_grid"]
    assert d["accuracy_m"] == crs.FALLBACK_ACCURACY_M == 1.0
    assert "Ballpark" in d["description"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # grid back: no warning
        (d,) = crs.describe_transforms(["EPSG:21781"], "EPSG:2056")
    assert d["operation"] == "grid"
