"""Tests of the sample-scene generator (tiny scene in tmp_path) and its truth helpers."""

from __future__ import annotations

import hashlib
import math
import tomllib
from datetime import datetime
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np
import pandas as pd
import pytest

from timelapse_velocity.camera import Camera
from timelapse_velocity.sample import scene as syn

W, H, NF = 160, 120, 3
KW = dict(n_frames=NF, width=W, height=H, uav_spacing_m=1.25, jitter_frames=[2])
SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene")
    calls = []
    summary = syn.make_scene(d, seed=3, progress=lambda step, f: calls.append((step, f)), **KW)
    assert calls and calls[-1] == ("done", 1.0)
    return d, summary


def _digest(folder: Path) -> dict:
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted((folder / "images").glob("*.jpg"))
    }


def test_same_seed_gives_identical_files(scene, tmp_path):
    d, _ = scene
    syn.make_scene(tmp_path, seed=3, write_pointcloud=False, **KW)
    assert _digest(tmp_path) == _digest(d)
    for name in ("survey.csv", "gnss.csv", "truth/frames.csv", "truth/survey_truth.csv"):
        assert (tmp_path / name).read_bytes() == (d / name).read_bytes(), name


def test_file_names_parse_to_local_times(scene):
    d, _ = scene
    frames = pd.read_csv(d / "truth" / "frames.csv")
    toml = tomllib.loads((d / "project.toml").read_text())
    fmt = toml["images"]["filename_time_format"]
    tz = ZoneInfo(toml["images"]["timezone"])
    files = sorted(p.name for p in (d / "images").glob("*.jpg"))
    assert files == list(frames["file"]) and len(files) == NF
    prev = None
    for name, iso in zip(frames["file"], frames["time"]):
        stem = Path(name).stem
        assert len(stem) == 16
        t = datetime.strptime(stem[:13], fmt).replace(tzinfo=tz)
        truth = datetime.fromisoformat(iso)
        assert abs((t - truth).total_seconds() + truth.microsecond / 1e6) < 1e-6
        assert int(stem[13:]) == truth.microsecond // 1000
        assert 12 <= t.hour < 13 and t.utcoffset().total_seconds() == 7200  # CEST
        if prev is not None:
            assert abs((t - prev).total_seconds() / 86400 - 7) < 1 / 24
        prev = t
    import cv2

    img = cv2.imread(str(d / "images" / files[0]))
    assert img.shape == (H, W, 3)
    band = max(6, round(14 * H / 768))
    assert np.median(img[:band]) < 30 and img[band + 1 :].mean() > 60  # black banner ...
    assert img[:band].max() > 150  # ... with white text


def test_laz_carries_crs_rgb_and_covers_view(scene):
    import laspy

    d, _ = scene
    las = laspy.read(d / "uav_2022.laz")
    assert las.header.point_format.id == 7 and str(las.header.version) == "1.4"
    assert las.header.parse_crs().to_epsg() == 2056
    assert np.allclose(las.header.scales, 0.001)
    assert np.all(np.abs(las.header.offsets[:2] - las.header.mins[:2]) < 2000)
    rgb = np.column_stack([las.red, las.green, las.blue]).astype(float)
    assert rgb.std(axis=0).min() > 1000 and rgb.max() > 20000  # 16-bit colour with texture
    cam = Camera.load_json(d / "truth" / "camera.json")
    xyz = np.column_stack([las.x, las.y, las.z])
    px, depth = cam.project(xyz)
    seen = cam.in_image(px) & (depth > 0)
    cover = np.zeros((H // 10, W // 10), bool)
    cover[
        (px[seen, 1] // 10).astype(int).clip(0, H // 10 - 1),
        (px[seen, 0] // 10).astype(int).clip(0, W // 10 - 1),
    ] = True
    assert cover[3:].all()  # every 10 px block below the ridge area holds cloud points
    # heights follow the true surface within the stated 2 cm noise
    truth = syn.load_truth(d)
    m = truth["model"]
    dz = las.z[:5000] - m.z(las.x[:5000] - m.E0, las.y[:5000] - m.N0)
    assert abs(np.std(dz) - 0.02) < 0.003 and abs(np.mean(dz)) < 0.003


def test_true_camera_projects_survey_points(scene):
    from timelapse_velocity.crs import transform_xyz

    d, _ = scene
    cam = Camera.load_json(d / "truth" / "camera.json")
    truth = pd.read_csv(d / "truth" / "survey_truth.csv")
    px, depth = cam.project(truth[["E", "N", "H"]].to_numpy())
    assert cam.in_image(px).all() and (depth > 40).all() and (depth < 500).all()
    survey = pd.read_csv(d / "survey.csv")
    assert list(survey.columns) == ["point_id", "time", "E", "N", "H", "source"]
    assert set(survey["source"]) == {"TS"} and survey["E"].between(6e5, 7e5).all()  # LV03
    lv95 = transform_xyz(survey[["E", "N", "H"]].to_numpy(), "EPSG:21781", "EPSG:2056")
    ts = truth[truth["point_id"].str.startswith("TS")]
    err = np.linalg.norm(lv95 - ts[["E", "N", "H"]].to_numpy(), axis=1)
    assert err.max() < 0.07 and 0.005 < np.median(err) < 0.03  # 1 cm noise per axis
    n_moving = survey.loc[survey["point_id"] < "TS10", "point_id"].nunique()
    assert n_moving == 5 and survey["point_id"].nunique() == 7
    gnss = pd.read_csv(d / "gnss.csv")
    assert set(gnss["source"]) == {"GNSS"} and gnss["E"].between(2.6e6, 2.7e6).all()
    # survey epochs never coincide with image times
    img_t = pd.to_datetime(pd.read_csv(d / "truth" / "frames.csv")["time"], utc=True)
    for t in pd.to_datetime(survey["time"], utc=True).unique():
        assert (abs(img_t - t) > pd.Timedelta(hours=1)).all()


def test_zones_and_velocity_truth(scene):
    import geopandas as gpd
    import rasterio
    from shapely.geometry import Point

    d, summary = scene
    z = gpd.read_file(d / "zones.gpkg", layer="zones")
    assert z.crs.to_epsg() == 2056 and set(z["zone"]) == {"moving", "stable"}
    moving = z[z["zone"] == "moving"].union_all()
    stable = z[z["zone"] == "stable"].union_all()
    pts = summary["survey_points"]
    for p in pts:
        inside = moving.contains(Point(p["E_ref"], p["N_ref"]))
        assert inside == (p["speed_m_per_day"] > 0), p
    # velocity raster = true_velocity_at at cell centres; 0 in stable polygons
    with rasterio.open(d / "truth" / "velocity.tif") as ds:
        assert ds.count == 4 and ds.crs.to_epsg() == 2056
        v = ds.read()
        rows, cols = np.nonzero(v[3] > 0)
        sel = slice(None, None, max(1, len(rows) // 300))
        E, N = rasterio.transform.xy(ds.transform, rows[sel], cols[sel])
    tv = syn.true_velocity_at(d, np.array(E), np.array(N))
    assert np.allclose(tv, v[:3, rows[sel], cols[sel]].T, atol=1e-6)
    c = stable.representative_point()
    assert np.all(syn.true_velocity_at(d, [c.x], [c.y]) == 0)
    speed = np.linalg.norm(v[:3], axis=0)
    assert 0.5 < speed.max() <= 0.7
    assert 0.1 <= summary["true_median_velocity_m_per_day"] <= 0.3


def test_forward_backward_advection_consistent(scene):
    d, _ = scene
    m = syn.load_truth(d)["model"]
    rng = np.random.default_rng(0)
    s = rng.uniform(120, 380, 400)
    l = rng.uniform(-110, 110, 400)
    x, y = m.from_sl(s, l)
    for days in (7.0, 140.5):
        xf, yf = m.flow(x, y, days)
        xb, yb = m.flow(xf, yf, -days)
        assert np.hypot(xb - x, yb - y).max() < 0.01
    # stable ground does not move at all
    xs, ys = m.from_sl(np.full(50, 200.0), np.linspace(150, 250, 50))
    assert np.all(m.velocity_h(xs, ys)[0] == 0)
    xf, yf = m.flow(xs, ys, 100.0)
    assert np.array_equal(xf, xs) and np.array_equal(yf, ys)
    # independent check of the integrator against a tight adaptive solver
    from scipy.integrate import solve_ivp

    def rhs(_, p):
        vx, vy = m.velocity_h(p[:1], p[1:])
        return [vx[0], vy[0]]

    for i in range(5):
        sol = solve_ivp(rhs, (0, 60.0), [x[i], y[i]], rtol=1e-10, atol=1e-9)
        xf, yf = m.flow(x[i : i + 1], y[i : i + 1], 60.0)
        assert math.hypot(sol.y[0, -1] - xf[0], sol.y[1, -1] - yf[0]) < 0.005


def _pixels(d, moving: bool, n: int = 40):
    truth = syn.load_truth(d)
    m, cam = truth["model"], truth["cameras"][0]
    view = syn._View(m, syn._tracer(truth), cam)
    taper = np.zeros(len(view.px))
    taper[view.hit] = m.body_taper(view.x[view.hit], view.y[view.hit])
    ok = view.hit & ((taper > 0.95) if moving else (taper == 0))
    ok &= (view.px[:, 0] > 10) & (view.px[:, 0] < W - 10) & (view.px[:, 1] > 25)
    idx = np.nonzero(ok)[0]
    idx = idx[np.linspace(0, len(idx) - 1, n).astype(int)]
    return view.px[idx] + 0.3, truth


def test_true_pixel_tracks_zero_on_stable_ground(scene):
    d, _ = scene
    px, truth = _pixels(d, moving=False)
    tr = syn.true_pixel_tracks(d, px, 0, [0, 1, 2])
    assert tr.shape == (3, len(px), 2)
    ok = np.isfinite(tr[1, :, 0])
    assert ok.mean() > 0.9
    assert np.abs(tr[0] - px).max() < 0.01
    assert np.abs(tr[1, ok] - px[ok]).max() < 0.01  # frame 1: no jitter, stable ground
    # frame 2 is jittered: stable points follow the pure-rotation warp of the pixel ray
    ref, cam2 = truth["cameras"][0], truth["cameras"][2]
    assert truth["frames"]["jitter_deg"][2] > 0.04
    expect, _ = cam2.project(ref.C + ref.rays(px))
    ok2 = np.isfinite(tr[2, :, 0])
    assert np.abs(tr[2, ok2] - expect[ok2]).max() < 0.01
    assert np.abs(tr[2, ok2] - px[ok2]).max() > 0.05  # the jitter is visible


def test_true_pixel_tracks_follow_truth_trajectory_on_body(scene):
    from scipy.integrate import solve_ivp

    d, _ = scene
    px, truth = _pixels(d, moving=True, n=12)
    m, cams, days = truth["model"], truth["cameras"], truth["days"]
    tr = syn.true_pixel_tracks(d, px, 0, [0, 1, 2])
    ok = np.isfinite(tr).all(axis=(0, 2))
    assert ok.mean() > 0.8
    view = syn._View(m, syn._tracer(truth), cams[0], px)

    def rhs(_, p):
        vx, vy = m.velocity_h(p[:1], p[1:])
        return [vx[0], vy[0]]

    for i in np.nonzero(ok)[0]:
        for j in (1, 2):
            sol = solve_ivp(rhs, (0, days[j]), [view.x[i], view.y[i]], rtol=1e-10, atol=1e-9)
            x, y = sol.y[:, -1]
            xyz = np.array([[x + m.E0, y + m.N0, float(m.z(np.array([x]), np.array([y]))[0])]])
            expect, _ = cams[j].project(xyz)
            assert np.abs(tr[j, i] - expect[0]).max() < 0.01
    disp = tr[1, ok] - tr[0, ok]
    assert np.median(np.hypot(*disp.T)) > 0.1  # the body visibly moves within a week
    assert np.median(disp[:, 1]) > 0  # downslope, towards the camera: down in the image


def test_sky_pixels_give_nan(scene):
    d, _ = scene
    truth = syn.load_truth(d)
    view = syn._View(truth["model"], syn._tracer(truth), truth["cameras"][0])
    sky = view.px[~view.hit & (view.px[:, 1] > 10)]
    assert 0.04 < len(sky) / (W * H) < 0.4  # sky in the top part, above the ridge
    assert sky[:, 1].max() < 0.45 * H
    tr = syn.true_pixel_tracks(d, sky[::7], 0, [0, 1])
    assert np.isnan(tr).all()


def test_project_toml_is_approximate(scene):
    d, _ = scene
    cfg = tomllib.loads((d / "project.toml").read_text())
    cam = Camera.load_json(d / "truth" / "camera.json")
    c = cfg["camera"]
    off = np.linalg.norm(np.array(c["position"]) - cam.C)
    assert 3.0 <= off <= 5.0
    az, pitch, _ = cam.angles
    assert 2.0 <= abs(c["azimuth_deg"] - az) <= 3.0 and 0.8 <= abs(c["pitch_deg"] - pitch) <= 1.2
    f_px = c["focal_length_mm"] * 1000 / c["pixel_size_um"]
    assert 0.03 < abs(f_px / cam.focal_px - 1) < 0.07
    assert cfg["pointcloud"]["path"] == "uav_2022.laz" and cfg["validation"]["crs"] == "EPSG:21781"
    assert cfg["validation"]["extra"][0] == {"path": "gnss.csv", "crs": "EPSG:2056"}
    assert cfg["tracking"]["batch_frames"] == 11 and cfg["zones"]["path"] == "zones.gpkg"


@pytest.mark.skipif(not (SAMPLE / "truth" / "scene.json").exists(), reason="no sample_data")
def test_committed_sample_data_is_complete():
    names = [
        "project.toml",
        "uav_2022.laz",
        "zones.gpkg",
        "survey.csv",
        "gnss.csv",
        "README.md",
        "truth/camera.json",
        "truth/frames.csv",
        "truth/velocity.tif",
        "truth/dem.tif",
        "truth/survey_truth.csv",
        "truth/scene.json",
    ]
    for n in names:
        assert (SAMPLE / n).exists(), n
    assert len(list((SAMPLE / "images").glob("m*.jpg"))) == 21
    total = sum(p.stat().st_size for p in SAMPLE.rglob("*") if p.is_file())
    assert total <= 20 * 1024 * 1024
    assert (SAMPLE / "uav_2022.laz").stat().st_size <= 12 * 1024 * 1024


def _match_shift(A, B, x, y, guess, r=12, R=20):
    """Sub-pixel shift of the (2r+1)^2 patch of A at (x, y) in B, searched around guess."""
    import cv2

    P = A[y - r : y + r + 1, x - r : x + r + 1]
    cx, cy = int(round(x + guess[0])), int(round(y + guess[1]))
    S = B[cy - R : cy + R + 1, cx - R : cx + R + 1]
    res = cv2.matchTemplate(S, P, cv2.TM_CCOEFF_NORMED)
    _, _, _, (k, j) = cv2.minMaxLoc(res)

    def sub(v0, v1, v2):
        den = v0 - 2 * v1 + v2
        return 0.0 if den == 0 else 0.5 * (v0 - v2) / den

    sx = sub(*res[j, k - 1 : k + 2]) if 0 < k < res.shape[1] - 1 else 0.0
    sy = sub(*res[j - 1 : j + 2, k]) if 0 < j < res.shape[0] - 1 else 0.0
    return np.array([cx - R + k + sx + r - x, cy - R + j + sy + r - y])


@pytest.mark.slow
def test_sample_images_move_as_the_truth_says(sample_dir):
    """Image-level check of the committed scene: patches matched between frames agree with
    true_pixel_tracks (stable ground to the matcher's noise, the body to ~0.3 px)."""
    import cv2

    frames = pd.read_csv(sample_dir / "truth" / "frames.csv")
    truth = syn.load_truth(sample_dir)
    m, cam = truth["model"], truth["cameras"][0]
    view = syn._View(m, syn._tracer(truth), cam)
    taper = np.zeros(len(view.px))
    taper[view.hit] = m.body_taper(view.x[view.hit], view.y[view.hit])
    inner = (
        (view.px[:, 0] > 40)
        & (view.px[:, 0] < cam.width - 40)
        & (view.px[:, 1] > 60)
        & (view.px[:, 1] < cam.height - 40)
    )
    rng = np.random.default_rng(1)
    jittered = int(np.nonzero(frames["jitter_deg"].to_numpy() > 0.1)[0][0])
    for a, b, stable_tol in ((2, 3, 0.05), (jittered - 1, jittered, 0.15)):
        A = cv2.imread(str(sample_dir / "images" / frames["file"][a]), 0).astype(np.float32)
        B = cv2.imread(str(sample_dir / "images" / frames["file"][b]), 0).astype(np.float32)
        for moving in (False, True):
            sel = inner & ((taper > 0.95) if moving else (view.hit & (taper == 0)))
            px = view.px[rng.choice(np.nonzero(sel)[0], 30, replace=False)]
            tr = syn.true_pixel_tracks(sample_dir, px, a, [a, b])
            ok = np.isfinite(tr).all(axis=(0, 2))
            d_true = tr[1, ok] - tr[0, ok]
            d_img = np.array(
                [_match_shift(A, B, int(x), int(y), g) for (x, y), g in zip(px[ok], d_true)]
            )
            err = np.hypot(*(d_img - d_true).T)
            if moving:
                along = ((d_img - d_true) * d_true).sum(1) / np.hypot(*d_true.T)
                assert np.median(np.hypot(*d_true.T)) > 1.0
                assert np.median(err) < 0.5 and abs(np.median(along)) < 0.2
            else:
                assert np.median(err) < stable_tol
