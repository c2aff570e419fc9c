"""Determinism (issue 8): two runs on the same inputs, in two different folders, write
identical outputs (sha256).

Byte-identical: velocities.gpkg (GeoPackage time stamps fixed by export.gpkg.file_timestamp),
rasters, CSV tables, figures, text tracks, Parquet artifacts. Compared canonically, with the
reason: report.md / report.html (a "written <time>" line), camera.json (per-iteration
registration timings), tracks3d.laz (LAS header creation date = the day of the run), work/
frames.parquet (absolute image paths; compared without the path column).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from output_digests import CANONICAL, GOLDEN, canonical_bytes, digest, output_files, platform_key
from scene_utils import requires_sample, small_scene  # tests/ is on sys.path

pytestmark = [pytest.mark.slow, requires_sample]

N_FRAMES = 7


def build_scene(root: Path) -> Path:
    """Copy of the sample scene with its first N_FRAMES frames, 300 grid points, 2 batches."""
    return small_scene(
        root,
        N_FRAMES,
        {"grid_points = 2000": "grid_points = 300", "batch_frames = 11": "batch_frames = 4"},
    )


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("determinism")
    tomls = [build_scene(root / name) for name in ("run_a", "run_b_other_folder")]
    env = {k: v for k, v in os.environ.items() if k != "SOURCE_DATE_EPOCH"}
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "timelapse_velocity.cli", "run", str(t), "-q"],
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        for t in tomls
    ]
    for p in procs:
        _, err = p.communicate(timeout=900)
        assert p.returncode == 0, err
    return [t.parent / "out" for t in tomls]


def test_two_runs_write_identical_outputs(two_runs):
    a, b = (output_files(o) for o in two_runs)
    assert a.keys() == b.keys()
    for must in (
        "velocities.gpkg",
        "validation.csv",
        "camera.json",
        "tracks3d.laz",
        "report.md",
        "report.html",
        "zone_weekly_summary.csv",
        "rasters/velocity_mean.tif",
        "work/tracks3d.parquet",
        "work/velocities.parquet",
        "work/reference_render.npz",
    ):
        assert must in a, must
    raw_equal, canon_equal, differ = [], [], []
    for rel in a:
        ra, rb = a[rel].read_bytes(), b[rel].read_bytes()
        if ra == rb:
            raw_equal.append(rel)
        elif Path(rel).name in CANONICAL and canonical_bytes(a[rel]) == canonical_bytes(b[rel]):
            canon_equal.append(rel)
        else:
            differ.append(rel)
    print(f"\n{len(raw_equal)} files byte-identical, canonical-only: {canon_equal}")
    assert differ == [], f"outputs differ between two runs: {differ}"
    # the GeoPackage and the rasters must be byte-identical, not just equal in content
    assert "velocities.gpkg" in raw_equal
    assert all(r in raw_equal for r in a if r.startswith("rasters/"))
    assert "validation.csv" in raw_equal


def test_geopackage_time_stamps_are_fixed(two_runs):
    import sqlite3

    import pandas as pd

    out = two_runs[0]
    con = sqlite3.connect(out / "velocities.gpkg")
    try:
        last = {r[0] for r in con.execute("SELECT last_change FROM gpkg_contents")}
        upd = {r[0] for r in con.execute("SELECT update_time FROM layer_styles")}
    finally:
        con.close()
    t_end = pd.read_parquet(out / "work" / "velocities.parquet")["t_end"].max()
    stamp = pd.Timestamp(t_end).tz_convert("UTC").floor("s")
    assert last == {stamp.strftime("%Y-%m-%dT%H:%M:%S.000Z")}
    assert {pd.Timestamp(u) for u in upd} == {stamp}


def test_source_date_epoch_sets_the_geopackage_stamp(tmp_path, monkeypatch):
    from timelapse_velocity.export.gpkg import file_timestamp

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1656000000")
    assert file_timestamp().isoformat() == "2022-06-23T16:00:00+00:00"
    monkeypatch.delenv("SOURCE_DATE_EPOCH")
    assert file_timestamp().isoformat() == "1970-01-01T00:00:00+00:00"


def test_outputs_match_the_golden_digests(two_runs):
    """The run's outputs equal, file for file, the digests recorded before (refactorings keep
    the outputs byte-identical). The bytes are defined for one platform (library versions,
    CPU flags): elsewhere the comparison is skipped with the difference named."""
    golden = json.loads(GOLDEN.read_text())
    here = platform_key()
    other = {k: (v, here.get(k)) for k, v in golden["platform"].items() if here.get(k) != v}
    if other:
        pytest.skip(
            f"golden digests recorded on another platform {other}; "
            "record them here with: python tests/output_digests.py --write"
        )
    now = digest(two_runs[0])
    assert sorted(now) == sorted(golden["files"]), "the set of output files changed"
    differ = sorted(rel for rel, sha in now.items() if golden["files"][rel] != sha)
    assert differ == [], (
        f"outputs differ from the golden digests: {differ} (an intended "
        "change: python tests/output_digests.py --write)"
    )
