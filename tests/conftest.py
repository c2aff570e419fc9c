"""Shared fixtures: paths of the bundled sample scene and the real Grabengufer data."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_data"
REAL = Path(os.environ.get("TLV_REAL_DATA", REPO.parent / "shared" / "real" / "grabengufer_wcam04"))

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def sample_dir() -> Path:
    if not (SAMPLE / "project.toml").is_file():
        pytest.skip("sample_data/ is missing; regenerate with `timelapse-velocity sample sample_data`")
    return SAMPLE


@pytest.fixture(scope="session")
def real_dir() -> Path:
    if not (REAL / "images").is_dir():
        pytest.skip(f"real Grabengufer data not found at {REAL} (set TLV_REAL_DATA)")
    return REAL
