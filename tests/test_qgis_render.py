"""scripts/render_qgis_png.py in a real QGIS (offscreen map renderer job).

A small run (3 tracks x 4 weekly intervals in June 2022, velocities in three colour classes)
is written with the core's exporters into tmp_path; the script renders it in a child process
(the QGIS process then loads only QGIS's own GDAL / PROJ) and the PNG is checked: size, not
blank, each track's points drawn in the colour of its velocity class from the stored style,
background where there is no data. Skipped without QGIS (Debian python3-qgis).
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from tables import grid_track_row  # tests/ is on sys.path

pytestmark = [pytest.mark.qgis, pytest.mark.slow]
if importlib.util.find_spec("qgis") is None:
    pytest.skip(
        "QGIS Python bindings (Debian python3-qgis) are not importable", allow_module_level=True
    )

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "render_qgis_png.py"
QML = REPO / "core" / "timelapse_velocity" / "styles" / "velocities.qml"
BACKGROUND = (246, 244, 239)
#: m/day per track -> classes 0 (0-0.01), 4 (0.1-0.2), 6 (> 0.5) of velocities.qml
SPEEDS = (0.004, 0.15, 0.7)


def class_colours() -> list[tuple[int, int, int]]:
    """Fill colour of each graduated class of the shipped velocities style (by range order)."""
    text = QML.read_text(encoding="utf-8")
    renderer = text[text.index("<renderer-v2") : text.index("</renderer-v2>")]
    cols = []
    for i in range(7):
        sym = renderer[renderer.index(f'<symbol type="marker" name="{i}"') :]
        m = re.search(r'name="color" value="(\d+),(\d+),(\d+),\d+"', sym)
        cols.append(tuple(int(g) for g in m.groups()))
    return cols


def make_run(out: Path):
    """Tracks moving east at SPEEDS, 20 m apart, weekly frames 2022-06-01 .. 2022-06-29."""
    from timelapse_velocity.export.gpkg import write_gpkg
    from timelapse_velocity.export.rasters import write_monthly_rasters

    times = pd.date_range("2022-06-01 12:00", periods=5, freq="7D", tz="Europe/Zurich")
    t3, vel = [], []
    for tid, v in enumerate(SPEEDS):
        e0, n0 = 2629000.0 + 20.0 * tid, 1105000.0 - 8.0 * tid
        for f, t in enumerate(times):
            t3.append(
                grid_track_row(
                    tid,
                    f,
                    t,
                    name=None,
                    E=e0 + 7 * v * f,
                    N=n0,
                    H=2500.0,
                    valid=True,
                )
            )
        for f in range(len(times) - 1):
            d = 7 * v
            vel.append(
                dict(
                    track_id=tid,
                    batch=0,
                    kind="grid",
                    t_start=times[f],
                    t_end=times[f + 1],
                    dt_days=7.0,
                    E=e0 + d * f,
                    N=n0,
                    H=2500.0,
                    dx_m=d,
                    dy_m=0.0,
                    dz_m=0.0,
                    d3d_m=d,
                    v3d_m_per_day=v,
                    vh_m_per_day=v,
                    vz_m_per_day=0.0,
                    azimuth_deg=90.0,
                    plunge_deg=0.0,
                    zone="moving",
                    above_lod=True,
                    outlier=False,
                )
            )
    t3, vel = pd.DataFrame(t3), pd.DataFrame(vel)
    write_gpkg(out / "velocities.gpkg", vel, t3, None, None, crs="EPSG:2056")
    write_monthly_rasters(out / "rasters", vel, resolution_m=4.0, crs="EPSG:2056")
    return vel


def render(png: Path, run: Path, *args) -> dict:
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    r = subprocess.run(
        [sys.executable, str(SCRIPT), str(png), str(run), *args],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def to_pixel(e, n, extent, size):
    xmin, ymin, xmax, ymax = extent
    w, h = size
    return (int((e - xmin) / (xmax - xmin) * w), int((ymax - n) / (ymax - ymin) * h))


def test_render_styled_points_over_raster(tmp_path):
    from PIL import Image

    run = tmp_path / "out"
    vel = make_run(run)
    png = tmp_path / "map.png"
    s = render(png, run, "--month", "2022-06")
    assert s["errors"] == [] and s["crs"] == "EPSG:2056" and s["raster"] == "velocity_2022-06.tif"
    assert s["size"] == [1200, 900] and s["n_points"] == len(vel) == 12
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    assert img.shape == (900, 1200, 3)
    assert img.std() > 5.0  # not blank
    # extent: the data padded to 4:3, in metres of EPSG:2056
    xmin, ymin, xmax, ymax = s["extent"]
    assert (xmax - xmin) / (ymax - ymin) == pytest.approx(4 / 3, rel=1e-3)
    assert xmin < vel.E.min() and xmax > vel.E.max() and ymin < vel.N.min() < vel.N.max() < ymax
    colours = class_colours()
    want = {0: colours[0], 1: colours[4], 2: colours[6]}
    for row in vel.itertuples():
        x, y = to_pixel(row.E, row.N, s["extent"], s["size"])
        px = img[y - 1 : y + 2, x - 1 : x + 2].reshape(-1, 3)
        dist = np.abs(px - np.array(want[row.track_id])).max(axis=1)
        assert dist.min() <= 12, (row.track_id, px.tolist(), want[row.track_id])
    # raster (4 m cells, grid on multiples of 4 m) under the points: class colour of the
    # cell's velocity at 60 % opacity over the background, at the centre of a cell of track 2
    x, y = to_pixel(2629042.0, 1104986.0, s["extent"], s["size"])
    blend = 0.6 * np.array(colours[6]) + 0.4 * np.array(BACKGROUND)
    assert np.abs(img[y, x] - blend).max() <= 15, (img[y, x].tolist(), blend.tolist())
    # corners are background (no data there); raster cells change the picture beyond the points
    for y, x in ((3, 3), (3, 1196), (896, 3), (896, 1196)):
        assert tuple(img[y, x]) == BACKGROUND
    coloured = (np.abs(img - np.array(BACKGROUND)).max(axis=2) > 30).mean()
    assert 0.005 < coloured < 0.5


def test_render_fill_and_month_selection(tmp_path):
    from PIL import Image

    run = tmp_path / "out"
    make_run(run)
    a = render(tmp_path / "a.png", run)  # default month: most valid cells -> June
    b = render(tmp_path / "b.png", run, "--month", "2022-06", "--fill-m", "12", "--size", "600x450")
    assert a["month"] == "2022-06" and b["size"] == [600, 450] and b["fill_m"] == 12.0
    ia = np.asarray(Image.open(tmp_path / "a.png").convert("RGB")).astype(int)
    ib = np.asarray(Image.open(tmp_path / "b.png").convert("RGB")).astype(int)
    frac = [(np.abs(i - np.array(BACKGROUND)).max(axis=2) > 30).mean() for i in (ia, ib)]
    assert frac[1] > frac[0]  # filled empty cells are drawn
    r = subprocess.run(
        [sys.executable, str(SCRIPT), str(tmp_path / "c.png"), str(run), "--month", "1999-01"],
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, QT_QPA_PLATFORM="offscreen"),
    )
    assert r.returncode != 0 and "no raster for --month 1999-01" in r.stderr
