"""CRS module: LV03 -> LV95 with and without the CHENyx06 grid, CRS parsing errors."""

import warnings

import numpy as np
import pytest

from timelapse_velocity import crs
from timelapse_velocity.errors import CRSError, InputError

needs_grid = pytest.mark.skipif(
    crs.ensure_swiss_grids() is None, reason="CHENyx06 grid not installed (Debian proj-data)"
)


@needs_grid
def test_lv03_to_lv95_with_grid_matches_swisstopo_value():
    # swisstopo reference (REFRAME): LV03 628000 / 105000 -> LV95 2627999.37 / 1104999.67
    out = crs.transform_xyz([[628000.0, 105000.0, 1000.0]], "EPSG:21781", "EPSG:2056")
    assert out.shape == (1, 3)
    assert abs(out[0, 0] - 2627999.37) < 0.01
    assert abs(out[0, 1] - 1104999.67) < 0.01
    assert abs(out[0, 2] - 1000.0) < 1e-6  # heights unchanged (LN02 both sides)
    info = crs.transformer("EPSG:21781", "EPSG:2056")
    assert info.used_grid and not info.fallback


@needs_grid
def test_hidden_grid_warns_and_reports_fallback_then_restores():
    with crs.hidden_swiss_grids():
        with pytest.warns(crs.GridFallbackWarning):
            info = crs.transformer("EPSG:21781", "EPSG:2056")
        assert info.fallback is True and info.used_grid is False
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out = crs.transform_xyz([[628000.0, 105000.0]], "EPSG:21781", "EPSG:2056")
        # Helmert/offset fallback: within ~1 m of the grid result, but not within 1 cm
        d = np.hypot(out[0, 0] - 2627999.37, out[0, 1] - 1104999.67)
        assert 0.05 < d < 1.5
    info = crs.transformer("EPSG:21781", "EPSG:2056")
    assert info.fallback is False and info.used_grid is True
    out = crs.transform_xyz([[628000.0, 105000.0]], "EPSG:21781", "EPSG:2056")
    assert abs(out[0, 0] - 2627999.37) < 0.01


def test_same_crs_is_identity_copy():
    xyz = np.array([[2600000.0, 1200000.0, 500.0]])
    out = crs.transform_xyz(xyz, "EPSG:2056", "EPSG:2056")
    assert np.array_equal(out, xyz) and out is not xyz


def test_unknown_crs_names_file_and_key():
    with pytest.raises(CRSError) as exc:
        crs.get_crs("EPSG:999999", path="project.toml", key="validation.crs")
    msg = str(exc.value)
    assert "project.toml" in msg and "validation.crs" in msg and "EPSG:999999" in msg
    assert isinstance(exc.value, InputError) and isinstance(exc.value, ValueError)


def test_missing_crs_is_an_error():
    with pytest.raises(CRSError, match=r"zones.gpkg.*\[zones.crs\].*required"):
        crs.get_crs(None, path="zones.gpkg", key="zones.crs")


def test_height_system_descriptions():
    assert "LHN95" in crs.height_system("EPSG:2056+5729")
    assert "LN02" in crs.height_system("EPSG:2056+5728")
    assert "LN02" in crs.height_system("EPSG:2056")
    assert "ellipsoidal" in crs.height_system("EPSG:4979")
