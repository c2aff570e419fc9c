"""Determinism (issue 8): two runs on the same inputs, in two different folders, write
identical outputs (sha256).

Byte-identical: velocities.gpkg (GeoPackage time stamps fixed by export.gpkg.file_timestamp),
rasters, CSV tables, figures, text tracks, Parquet artifacts. Compared canonically, with the
reason: report.md / report.html (a "written <time>" line), camera.json (per-iteration
registration timings), tracks3d.laz (LAS header creation date = the day of the run), work/
frames.parquet (absolute image paths; compared without the path column).
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from scene_utils import requires_sample, small_scene  # tests/ is on sys.path

pytestmark = [pytest.mark.slow, requires_sample]

N_FRAMES = 7


def build_scene(root: Path) -> Path:
    """Copy of the sample scene with its first N_FRAMES frames, 300 grid points, 2 batches."""
    return small_scene(root, N_FRAMES, {"grid_points = 2000": "grid_points = 300",
                                        "batch_frames = 11": "batch_frames = 4"})


_WRITTEN = re.compile(rb"written \d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00")
#: how much stabilisation / tracking reused from their caches (run history, not data)
_CACHE_COUNTS = re.compile(rb"(n_(?:[a-z]+_)?(?:computed|reused)): \d+")

#: files compared canonically (the rest byte for byte) and why
CANONICAL = {
    "report.md": "the 'written <UTC time>' line and the stabilisation cache counts",
    "report.html": "the 'written <UTC time>' line and the stabilisation cache counts",
    "camera.json": "registration iteration timings ('seconds')",
    "tracks3d.laz": "LAS header creation date (day of the run)",
    "frames.parquet": "absolute image paths (column 'path')",
    "stabilize.parquet": "absolute image paths and file signatures of the incremental "
                         "stabilisation cache (columns 'path', 'signature', 'settings_key')",
}
PATH_COLUMNS = ("path", "signature", "settings_key")


def canonical_bytes(path: Path) -> bytes:
    data = path.read_bytes()
    if path.name in ("report.md", "report.html"):
        return _CACHE_COUNTS.sub(rb"\1: <n>", _WRITTEN.sub(b"written <time>", data))
    if path.name == "camera.json":
        d = json.loads(data)
        for it in d.get("iterations") or []:
            it.pop("seconds", None)
        return json.dumps(d, sort_keys=True).encode()
    if path.suffix in (".laz", ".las"):
        b = bytearray(data)
        b[90:94] = b"\0\0\0\0"              # header: creation day of year (u16), year (u16)
        return bytes(b)
    if path.name in ("frames.parquet", "stabilize.parquet"):
        import pandas as pd

        df = pd.read_parquet(path)
        if "path" in df:
            df["path"] = [Path(p).name for p in df["path"]]
        df = df.drop(columns=[c for c in PATH_COLUMNS[1:] if c in df])
        return df.to_json(orient="records", date_format="iso", double_precision=15).encode()
    return data


def digest(out: Path) -> dict[str, tuple[str, bool]]:
    """relative path -> (sha256 of the raw bytes, raw bytes identical is required)."""
    res = {}
    for p in sorted(out.rglob("*")):
        rel = p.relative_to(out).as_posix()
        if p.is_file() and not rel.startswith(("work/state/", "work/batches/")) \
                and p.name != ".lock":     # batches/: content-addressed tracking cache
            res[rel] = p
    return res


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("determinism")
    tomls = [build_scene(root / name) for name in ("run_a", "run_b_other_folder")]
    env = {k: v for k, v in os.environ.items() if k != "SOURCE_DATE_EPOCH"}
    procs = [subprocess.Popen([sys.executable, "-m", "timelapse_velocity.cli", "run", str(t),
                               "-q"], stderr=subprocess.PIPE, text=True, env=env)
             for t in tomls]
    for p in procs:
        _, err = p.communicate(timeout=900)
        assert p.returncode == 0, err
    return [t.parent / "out" for t in tomls]


def test_two_runs_write_identical_outputs(two_runs):
    a, b = (digest(o) for o in two_runs)
    assert a.keys() == b.keys()
    for must in ("velocities.gpkg", "validation.csv", "camera.json", "tracks3d.laz",
                 "report.md", "report.html", "zone_weekly_summary.csv",
                 "rasters/velocity_mean.tif", "work/tracks3d.parquet",
                 "work/velocities.parquet", "work/reference_render.npz"):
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
