"""Small derived copies of the bundled sample scene for tests that run the pipeline often."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"
#: skip a module cleanly when the bundled sample scene is missing
requires_sample = pytest.mark.skipif(
    not (SAMPLE / "project.toml").is_file(), reason="sample_data/ missing"
)
INPUTS = ("uav_2022.laz", "zones.gpkg", "survey.csv", "gnss.csv")


def small_scene(
    root: Path, n_frames: int, settings: dict[str, str], *, link_inputs: bool = False
) -> Path:
    """Copy the first ``n_frames`` sample frames and the inputs into ``root`` (inputs
    symlinked when ``link_inputs``) and write project.toml with each ``old -> new`` line
    replacement of ``settings`` applied (every ``old`` must occur). -> project.toml path."""
    (root / "images").mkdir(parents=True)
    for p in sorted((SAMPLE / "images").glob("*.jpg"))[:n_frames]:
        shutil.copy2(p, root / "images" / p.name)
    for name in INPUTS:
        if link_inputs:
            os.symlink(SAMPLE / name, root / name)
        else:
            shutil.copy2(SAMPLE / name, root / name)
    text = (SAMPLE / "project.toml").read_text()
    for old, new in settings.items():
        assert old in text, old
        text = text.replace(old, new)
    (root / "project.toml").write_text(text)
    return root / "project.toml"


def quick_scene(root: Path, n_frames: int) -> Path:
    """:func:`small_scene` set up for a quick run: 300 grid points, one batch of all
    ``n_frames`` frames, one registration iteration, inputs linked. -> project.toml path."""
    return small_scene(
        root,
        n_frames,
        {
            "grid_points = 2000": "grid_points = 300",
            "batch_frames = 11": f"batch_frames = {n_frames}",
            "iterations = 3": "iterations = 1",
        },
        link_inputs=True,
    )
