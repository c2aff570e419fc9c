"""Writers of the sample scene's non-image files: truth rasters, zones, survey, UAV LAZ,
project.toml and README (all in EPSG:2056 unless stated; survey.csv in EPSG:21781)."""

from __future__ import annotations

import math
from datetime import UTC, datetime, timedelta
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np
import pyproj
from affine import Affine

from ..crs import transform_xyz
from ..io_utils import atomic_path, atomic_write_text
from .render import shade, sun_vector
from .terrain import SceneModel

VIS_CELL = 5.0


def visibility_cells(model: SceneModel, view) -> dict:
    """5 m cells (local x/y) that hold at least one reference-frame ray hit."""
    h = view.hit
    x, y = view.x[h], view.y[h]
    x0 = math.floor(x.min() / VIS_CELL) * VIS_CELL - 8 * VIS_CELL
    y0 = math.floor(y.min() / VIS_CELL) * VIS_CELL - 8 * VIS_CELL
    nx = int(math.ceil((x.max() - x0) / VIS_CELL)) + 9
    ny = int(math.ceil((y.max() - y0) / VIS_CELL)) + 9
    mask = np.zeros((ny, nx), bool)
    mask[((y - y0) // VIS_CELL).astype(int), ((x - x0) // VIS_CELL).astype(int)] = True
    return {"x0": x0, "y0": y0, "cell": VIS_CELL, "mask": mask}


def _vis_polygon(model, vis, dilate_cells: int = 0):
    """Shapely (multi)polygon of the visible cells in LV95."""
    import rasterio.features
    from scipy.ndimage import binary_closing, binary_dilation
    from shapely.geometry import shape
    from shapely.ops import unary_union

    m = binary_closing(vis["mask"], iterations=2)
    if dilate_cells:
        m = binary_dilation(m, iterations=dilate_cells)
    c = vis["cell"]
    ny = m.shape[0]
    tr = Affine(c, 0.0, model.E0 + vis["x0"], 0.0, -c, model.N0 + vis["y0"] + ny * c)
    polys = [
        shape(g)
        for g, v in rasterio.features.shapes(m[::-1].astype(np.uint8), mask=m[::-1], transform=tr)
        if v
    ]
    return unary_union(polys)


def velocity_summary(model: SceneModel, view) -> dict:
    """True median 3D speed of the visible moving area (1 m cells and per pixel), m/day."""
    h = view.hit & view.moving & view.inner
    x, y = view.x[h], view.y[h]
    cells = np.unique(np.column_stack([np.floor(x), np.floor(y)]), axis=0) + 0.5
    v_cell = np.linalg.norm(model.velocity3d(cells[:, 0], cells[:, 1]), axis=1)
    v_px = np.linalg.norm(model.velocity3d(x, y), axis=1)
    med = float(np.median(v_cell))
    return {
        "true_median_velocity_m_per_day": med,
        "true_median_moving_v3d_m_per_day": med,  # alias read by the CLI
        "true_median_velocity_pixels_m_per_day": float(np.median(v_px)),
        "true_max_velocity_m_per_day": float(v_cell.max()),
        "true_velocity_p10_p90_m_per_day": [
            float(np.percentile(v_cell, 10)),
            float(np.percentile(v_cell, 90)),
        ],
        "visible_moving_area_m2": int(len(cells)),
        "moving_pixel_fraction": float(h.sum() / view.inner.sum()),
    }


def _write_tif(
    path: Path, bands: np.ndarray, west: float, north: float, res: float, descriptions, tags: dict
) -> None:
    import rasterio

    bands = np.asarray(bands, np.float32)
    prof = {
        "driver": "GTiff",
        "width": bands.shape[2],
        "height": bands.shape[1],
        "count": bands.shape[0],
        "dtype": "float32",
        "crs": "EPSG:2056",
        "transform": Affine(res, 0.0, west, 0.0, -res, north),
        "nodata": np.nan,
        "compress": "deflate",
        "predictor": 3,
        "tiled": True,
    }
    with atomic_path(path) as tmp:
        with rasterio.open(tmp, "w", **prof) as ds:
            ds.write(bands)
            for i, d in enumerate(descriptions, 1):
                ds.set_band_description(i, d)
            ds.update_tags(**tags)


def write_truth_rasters(model: SceneModel, truth_dir: Path, vis) -> None:
    """truth/velocity.tif (vE, vN, vH m/day, moving mask; 2 m) and truth/dem.tif (1 m)."""
    st = model.vg_step
    ny, nx, _ = model.vgrid.shape
    res = 2.0
    x_lo, y_lo = model.vg_x0 - 10, model.vg_y0 - 10
    x_hi, y_hi = model.vg_x0 + nx * st + 10, model.vg_y0 + ny * st + 10
    west = math.floor((model.E0 + x_lo) / res) * res
    north = math.ceil((model.N0 + y_hi) / res) * res
    w = int(math.ceil((model.E0 + x_hi - west) / res))
    h = int(math.ceil((north - (model.N0 + y_lo)) / res))
    E = west + res * (np.arange(w) + 0.5)
    N = north - res * (np.arange(h) + 0.5)
    EE, NN = np.meshgrid(E - model.E0, N - model.N0)
    v = model.velocity3d(EE, NN)
    mask = model.moving_mask(EE, NN).astype(np.float32)
    _write_tif(
        truth_dir / "velocity.tif",
        [v[..., 0], v[..., 1], v[..., 2], mask],
        west,
        north,
        res,
        ["vE_m_per_day", "vN_m_per_day", "vH_m_per_day", "moving_mask"],
        {"units": "m/day", "method": "synthetic truth (steady field)"},
    )
    c = vis["cell"]
    mny, mnx = vis["mask"].shape
    res = 1.0
    west = math.floor(model.E0 + vis["x0"])
    north = math.ceil(model.N0 + vis["y0"] + mny * c)
    w, h = int(mnx * c), int(mny * c)
    E = west + res * (np.arange(w) + 0.5)
    N = north - res * (np.arange(h) + 0.5)
    EE, NN = np.meshgrid(E - model.E0, N - model.N0)
    _write_tif(
        truth_dir / "dem.tif",
        [model.z(EE, NN)],
        west,
        north,
        res,
        ["height_m"],
        {"units": "m", "method": "synthetic truth surface (LN02 heights)"},
    )


def _body_polygon_sl(model: SceneModel, n: int = 80):
    lb, b = model.params["lobe"], model.params["body"]
    hw = lb["half_width"]
    ls = np.linspace(-hw, hw, n)
    front = lb["front_s"] + lb["front_curv"] * ls * ls - b["toe"]
    top = np.full(n, lb["top_s"] + 10.0)
    s = np.concatenate([front, top[::-1]])
    l = np.concatenate([ls, ls[::-1]])
    return s, l


def write_zones(model: SceneModel, path: Path, vis) -> None:
    """zones.gpkg, layer ``zones``: ``moving`` (support of the velocity field) and the
    visible parts of two stable areas beside the body (EPSG:2056)."""
    import geopandas as gpd
    from shapely.geometry import Polygon, box

    s, l = _body_polygon_sl(model)
    x, y = model.from_sl(s, l)
    body = Polygon(np.column_stack([x + model.E0, y + model.N0]))
    visible = _vis_polygon(model, vis).buffer(-6.0)
    geoms, names = [body], ["moving"]
    for s_rng, l_rng in (((150.0, 330.0), (-330.0, -128.0)), ((110.0, 300.0), (128.0, 330.0))):
        sl = box(s_rng[0], l_rng[0], s_rng[1], l_rng[1])
        xs, ys = model.from_sl(*np.asarray(sl.exterior.coords).T)
        poly = Polygon(np.column_stack([xs + model.E0, ys + model.N0]))
        poly = poly.intersection(visible).difference(body.buffer(15.0))
        if not poly.is_empty and poly.area > 400:
            if poly.geom_type == "MultiPolygon":
                poly = max(poly.geoms, key=lambda g: g.area)
            geoms.append(poly.simplify(1.0))
            names.append("stable")
    gdf = gpd.GeoDataFrame({"zone": names}, geometry=geoms, crs="EPSG:2056")
    if path.exists():
        path.unlink()
    gdf.to_file(path, layer="zones", driver="GPKG")


def _pick_survey_pixels(model, view, cam, rng):
    """Reference positions (local x, y) of 5 moving and 2 stable survey points."""
    W, H = cam.width, cam.height
    margin = 0.08 * W
    u, v = view.px[:, 0], view.px[:, 1]
    inner = view.hit & (u > margin) & (u < W - margin) & (v > 0.12 * H) & (v < H - margin)
    speed = np.zeros(len(u))
    speed[view.moving] = np.linalg.norm(
        model.velocity3d(view.x[view.moving], view.y[view.moving]), axis=1
    )
    taper = np.zeros(len(u))
    taper[view.moving] = model.body_taper(view.x[view.moving], view.y[view.moving])
    chosen = []
    cand = np.nonzero(inner & view.moving & (taper > 0.9))[0]
    order = np.argsort(speed[cand])
    for q in (0.08, 0.3, 0.55, 0.8, 0.999):
        centre = int(q * (len(order) - 1))
        for k in list(range(centre, len(order))) + list(range(centre - 1, -1, -1)):
            i = cand[order[k]]
            if all(math.hypot(view.x[i] - view.x[j], view.y[i] - view.y[j]) > 25 for j in chosen):
                chosen.append(i)
                break
    stable = np.nonzero(inner & ~view.moving)[0]
    ts = np.array([model.body_taper(view.x[stable], view.y[stable])]).ravel()
    stable = stable[ts == 0]
    st_choice = []
    far = stable[
        np.linalg.norm(
            np.column_stack([view.x[stable], view.y[stable]]) - _body_centre(model), axis=1
        )
        > 130
    ]
    for i in rng.permutation(far):
        if (
            all(math.hypot(view.x[i] - view.x[j], view.y[i] - view.y[j]) > 60 for j in st_choice)
            and abs(u[i] - W / 2) > 0.2 * W
        ):
            st_choice.append(i)
        if len(st_choice) == 2:
            break
    return chosen, st_choice


def _body_centre(model):
    lb = model.params["lobe"]
    x, y = model.from_sl(0.5 * (lb["front_s"] + lb["top_s"]), 0.0)
    return np.array([x, y])


def write_survey(model, view, cam, out: Path, t_ref: datetime, frames, seed: int) -> list[dict]:
    """survey.csv (TS, LV03, 1 cm noise), gnss.csv (LV95, 2 cm), truth/survey_truth.csv."""
    rng = np.random.default_rng(seed + 500)
    tz = ZoneInfo("Europe/Zurich")
    moving, stable = _pick_survey_pixels(model, view, cam, rng)
    pts = [(f"TS{k + 1:02d}", view.x[i], view.y[i]) for k, i in enumerate(moving)]
    pts += [(f"TS{k + 11:02d}", view.x[i], view.y[i]) for k, i in enumerate(stable)]
    last = frames[-1]["time"]
    ts_epochs = []
    d = t_ref.date() + timedelta(days=3)
    while datetime(d.year, d.month, d.day, tzinfo=tz) < last + timedelta(days=4):
        ts_epochs.append(
            datetime(d.year, d.month, d.day, 9, 0, tzinfo=tz)
            + timedelta(minutes=float(rng.integers(0, 420)))
        )
        d = d + timedelta(days=21 + int(rng.integers(-2, 3)))
    gnss_epochs = [
        datetime(t_ref.year, t_ref.month, t_ref.day, 12, tzinfo=UTC)
        - timedelta(days=4)
        + timedelta(days=14 * k)
        for k in range(int((last - t_ref).days / 14) + 2)
    ]
    # GNSS antenna on the fastest visible boulder
    gi = moving[-1]
    gnss = ("GNSS1", view.x[gi] + 1.5, view.y[gi] + 1.0)
    truth_rows, ts_rows, gnss_rows = [], [], []
    summary = []
    for pid, x0, y0 in pts + [gnss]:
        epochs = gnss_epochs if pid == "GNSS1" else ts_epochs
        vel = model.velocity3d(np.array([x0]), np.array([y0]))[0]
        summary.append(
            {
                "point_id": pid,
                "E_ref": x0 + model.E0,
                "N_ref": y0 + model.N0,
                "speed_m_per_day": float(np.linalg.norm(vel)),
            }
        )
        for t in epochs:
            days = (t - t_ref).total_seconds() / 86400.0
            x, y = model.flow(np.array([x0]), np.array([y0]), days)
            xyz = np.array([x[0] + model.E0, y[0] + model.N0, float(model.z(x, y)[0])])
            iso = t.isoformat(timespec="seconds")
            truth_rows.append((pid, iso, *xyz))
            if pid == "GNSS1":
                gnss_rows.append((pid, iso, *(xyz + rng.normal(0, 0.02, 3)), "GNSS"))
            else:
                ts_rows.append((pid, iso, xyz + rng.normal(0, 0.01, 3)))
    lv03 = transform_xyz(np.array([r[2] for r in ts_rows]), "EPSG:2056", "EPSG:21781")
    hdr = "point_id,time,E,N,H,source\n"
    atomic_write_text(
        out / "survey.csv",
        hdr
        + "".join(
            f"{r[0]},{r[1]},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f},TS\n" for r, p in zip(ts_rows, lv03)
        ),
    )
    atomic_write_text(
        out / "gnss.csv",
        hdr
        + "".join(f"{r[0]},{r[1]},{r[2]:.4f},{r[3]:.4f},{r[4]:.4f},{r[5]}\n" for r in gnss_rows),
    )
    atomic_write_text(
        out / "truth" / "survey_truth.csv",
        "point_id,time,E,N,H\n"
        + "".join(f"{r[0]},{r[1]},{r[2]:.5f},{r[3]:.5f},{r[4]:.5f}\n" for r in truth_rows),
    )
    return summary


def uav_cells(vis) -> np.ndarray:
    """The 5 m cells the UAV cloud covers: the visible cells, closed and dilated by 25 m."""
    from scipy.ndimage import binary_closing, binary_dilation

    return binary_dilation(binary_closing(vis["mask"], iterations=2), iterations=5)


def spacing_for_points(vis, n_points: int) -> float:
    """The UAV grid spacing (m) whose cloud comes closest to ``n_points`` points.

    The cloud holds ``per**2`` points in each covered cell (``per = cell / spacing``), so the
    count can only be hit to within about ``2 / per`` (1 M points: ~14 %, 10 M: ~5 %)."""
    cells = int(uav_cells(vis).sum())
    c = vis["cell"]
    per = max(1, int(round(math.sqrt(n_points / max(cells, 1)))))
    # closest per**2 * cells to the target (round() on the root can miss by one)
    per = min(
        (p for p in (per - 1, per, per + 1) if p >= 1), key=lambda p: abs(p * p * cells - n_points)
    )
    return c / per


def write_uav_laz(
    model: SceneModel,
    path: Path,
    vis,
    uav_time: datetime,
    t_ref: datetime,
    seed: int,
    spacing: float,
) -> dict:
    """UAV-like coloured point cloud (LAS 1.4 PF7, EPSG:2056) over the visible terrain + 25 m,
    acquired at ``uav_time`` (the moving body's texture is displaced accordingly)."""
    import laspy

    rng = np.random.default_rng(seed + 900)
    m = uav_cells(vis)
    c = vis["cell"]
    per = int(round(c / spacing))
    iy, ix = np.nonzero(m)
    sub = (np.arange(per) + 0.5) * (c / per)
    gx, gy = np.meshgrid(sub, sub)
    x = (vis["x0"] + ix[:, None] * c + gx.ravel()[None]).ravel()
    y = (vis["y0"] + iy[:, None] * c + gy.ravel()[None]).ravel()
    x = x + rng.uniform(-0.3, 0.3, x.size) * spacing
    y = y + rng.uniform(-0.3, 0.3, y.size) * spacing
    days = (uav_time - t_ref).total_seconds() / 86400.0
    sun = sun_vector(115.0, 38.0)
    rgb = np.empty((x.size, 3), np.uint16)
    z = np.empty(x.size)
    for a in range(0, x.size, 400_000):
        sl = slice(a, a + 400_000)
        xs, ys = x[sl], y[sl]
        z[sl] = model.z(xs, ys)
        ax, ay = xs.copy(), ys.copy()
        mv = model.moving_mask(xs, ys)
        ax[mv], ay[mv] = model.flow(xs[mv], ys[mv], -days)
        alb = model.albedo(ax, ay, np.full(xs.size, spacing))
        lin = shade(alb, model.normals(xs, ys, z[sl]), sun, ambient=0.55, direct=0.8)
        lin = lin * np.array([1.05, 1.0, 0.92])
        v = np.clip(lin, 0, 1) ** (1 / 2.2)
        rgb[sl] = np.round(v * 65535).astype(np.uint16)
    z = z + rng.normal(0, 0.02, z.size)
    E, N = x + model.E0, y + model.N0
    hdr = laspy.LasHeader(point_format=7, version="1.4")
    hdr.scales = np.array([0.001, 0.001, 0.001])
    hdr.offsets = np.array(
        [
            math.floor(E.min() / 1000) * 1000,
            math.floor(N.min() / 1000) * 1000,
            math.floor(z.min() / 100) * 100,
        ]
    )
    hdr.add_crs(pyproj.CRS("EPSG:2056"))
    hdr.global_encoding.gps_time_type = laspy.header.GpsTimeType.STANDARD
    las = laspy.LasData(hdr)
    las.x, las.y, las.z = E, N, z
    las.red, las.green, las.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    las.classification = np.full(E.size, 2, np.uint8)
    gps = (uav_time - datetime(1980, 1, 6, tzinfo=UTC)).total_seconds() - 1e9 + 18
    las.gps_time = np.full(E.size, gps)
    with atomic_path(path) as tmp:
        las.write(str(tmp), do_compress=True)
    return {
        "n_points": int(E.size),
        "spacing_m": spacing,
        "time": uav_time.isoformat(),
        "size_bytes": path.stat().st_size,
    }


#: the [zones] and survey sections of the sample projects' project.toml
_ZONES_AND_SURVEYS = """[zones]
path = "zones.gpkg"

[validation]
path = "survey.csv"
crs = "EPSG:21781"

[[validation.extra]]
path = "gnss.csv"
crs = "EPSG:2056"
"""


def _project_and_images(name: str) -> str:
    """The [project] and [images] sections of a sample project.toml (images named by time)."""
    return f"""[project]
name = "{name}"
crs = "EPSG:2056"
output_dir = "out"

[images]
dir = "images"
pattern = "*.jpg"
timestamp = "filename"
filename_time_format = "m%y%m%d%H%M%S"
timezone = "Europe/Zurich"
"""


def _camera_and_cloud(note: str, pos, angles, f_mm: float, pix_um: float, digits) -> str:
    """The [camera] (approximate: ``note`` says how) and [pointcloud] sections; ``digits``:
    decimals of the position, the angles, the focal length and the pixel size."""
    dp, da, df, dx = digits
    az, pitch, roll = angles
    return f"""[camera]                      # approximate ({note})
position = [{pos[0]:.{dp}f}, {pos[1]:.{dp}f}, {pos[2]:.{dp}f}]
azimuth_deg = {az:.{da}f}
pitch_deg = {pitch:.{da}f}
roll_deg = {roll:.{da}f}
focal_length_mm = {f_mm:.{df}f}
pixel_size_um = {pix_um:.{dx}f}
distortion = "auto"

[pointcloud]
path = "uav_2022.laz"
colour = "rgb"
"""


#: how far the sample's approximate camera is off
SAMPLE_NOTE = "about 4 m, 2.5 deg, 1 deg, 5 % off the truth"


def write_project_toml(
    path: Path, cam, seed: int, *, grid_points: int = 2000, batch_frames: int = 11
) -> None:
    """project.toml with an approximate camera (pose and focal off as a user would guess)."""
    rng = np.random.default_rng(seed + 77)
    az, pitch, _ = cam.angles
    d = rng.normal(size=3)
    d = d / np.linalg.norm(d) * 4.0
    pos = cam.C + d
    sc = cam.width / 1024.0
    pix_um = 5.6 / sc
    f_mm = cam.focal_px * pix_um / 1000.0 * 1.05
    text = f"""# Sample project (synthetic scene, seed {seed}); see README.md.
{_project_and_images("sample-grabengufer")}
{_camera_and_cloud(SAMPLE_NOTE, pos, (az + 2.5, pitch - 1.0, 0.0), f_mm, pix_um, (1, 1, 2, 3))}
[registration]
matcher = "sift"
iterations = 3
max_assign_px = 2.5
max_reprojection_px = 2.0

[tracking]
method = "klt"
grid_points = {grid_points}
batch_frames = {batch_frames}

{_ZONES_AND_SURVEYS}
[export]
raster_resolution_m = 2.0
monthly_rasters = true
"""
    atomic_write_text(path, text)


def write_variant_project_toml(path: Path, cam, pixel_um: float, approx: dict, name: str) -> None:
    """project.toml of a scene-family scene: the default settings (no [registration] or
    [tracking] tuning), an approximate camera off by ``approx`` (``offset_m`` (3,) E/N/H m,
    ``angles_deg`` (3,) azimuth/pitch/roll, ``focal_scale``), principal point not given."""
    az, pitch, roll = cam.angles
    pos = cam.C + np.asarray(approx["offset_m"], float)
    da, dp, dr = (float(v) for v in approx["angles_deg"])
    f_mm = cam.focal_px * pixel_um / 1000.0 * float(approx["focal_scale"])
    note, angles = "offsets in truth/spec.json", (az + da, pitch + dp, roll + dr)
    text = f"""# Scene-family project {name} (synthetic, see truth/spec.json); default settings.
{_project_and_images(name)}
{_camera_and_cloud(note, pos, angles, f_mm, pixel_um, (2, 3, 4, 4))}
[registration]

{_ZONES_AND_SURVEYS}"""
    atomic_write_text(path, text)


def write_readme(path: Path, s: dict) -> None:
    p = s["params"]
    text = f"""# Sample data: synthetic Grabengufer-like webcam scene

Generated by `timelapse_velocity.sample.scene.make_scene` (seed {s["seed"]}); regenerate with

    python -m timelapse_velocity.sample.scene sample_data --seed {s["seed"]}

(or `timelapse-velocity sample DIR`). Everything is synthetic; the ground truth is in `truth/`.

- `images/` - {s["n_frames"]} weekly JPEGs {s["width"]}x{s["height"]} from {s["t_ref"][:10]},
  about 12:00-13:00 local time, named `mYYMMDDhhmmssmmm.jpg` (Europe/Zurich). Effects: changing
  sun, sensor noise, vignetting, a burnt-in text banner (top ~14 rows), two fog frames, snow
  (remaining patches on the first two frames, a fresh dusting on the last), small camera jitter
  on a few frames (see `truth/frames.csv`).
- `uav_2022.laz` - coloured point cloud (LAS 1.4, PF 7, EPSG:2056), acquired {s["uav"]["time"][:10] if "uav" in s else "-"}
  (3 weeks before the first image: moving material is displaced there), {s.get("uav", {}).get("n_points", 0):,} points.
- `zones.gpkg` - layer `zones`, field `zone` (`moving`, `stable`), EPSG:2056.
- `survey.csv` - total-station points (EPSG:21781 / LV03, 1 cm noise); `gnss.csv` - one GNSS
  point (EPSG:2056, 2 cm noise).
- `project.toml` - the project, with an *approximate* camera (position ~4 m, azimuth 2.5 deg,
  pitch 1 deg, focal length 5 % off).
- `truth/` - `camera.json` (true reference camera), `frames.csv` (time, jitter, fog, snow, sun),
  `velocity.tif` (vE, vN, vH m/day + moving mask), `dem.tif` (true surface, 1 m),
  `survey_truth.csv` (noise-free LV95 positions), `scene.json` (parameters and summary).

Generation takes about 50 s of CPU time on one core. The JPEG bytes are reproducible for a
given OpenCV/libjpeg build; the arrays behind them are deterministic in the seed.

True velocity field: steady, downslope, 0 on stable ground; median 3D speed of the visible
moving area {s["true_median_velocity_m_per_day"]:.3f} m/day (max {s["true_max_velocity_m_per_day"]:.2f} m/day).
Camera azimuth {p["camera"]["azimuth_deg"]:.2f} deg, focal {s["camera_true"]["focal_px"]:.0f} px,
k1 -0.05, k2 0.01.
"""
    atomic_write_text(path, text)
