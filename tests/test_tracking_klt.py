"""KLT tracker against synthetic sequences with exact sub-pixel motion
(tests/_tracking_synth.py)."""

import cv2
import numpy as np
import pytest
from conftest import REAL as REAL_DATA  # tests/ is on sys.path

from timelapse_velocity.errors import InputError
from timelapse_velocity.tracking import (
    FLAG_INTERPOLATED,
    FLAG_LOST,
    FLAG_UNSTABLE_FRAME,
    grid_queries,
    make_tracker,
)

# --- synthetic sequences: a textured patch moving by an exact sub-pixel step, still background
RECT = (120.0, 80.0, 220.0, 170.0)  # moving patch in frame-0 pixels: x0, y0, x1, y1
STEP = np.array([0.73, 0.41])  # patch motion per frame (px)


def texture(width=320, height=240, seed=0, sigma=2.0):
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.normal(size=(height, width)).astype(np.float32), (0, 0), sigma)
    noise = (noise - noise.mean()) / noise.std()
    return np.clip(128 + 40 * noise, 0, 255).astype(np.float32)


def in_rect(xy, rect=RECT, pad=0.0):
    x0, y0, x1, y1 = rect
    return (
        (xy[..., 0] >= x0 - pad)
        & (xy[..., 0] <= x1 + pad)
        & (xy[..., 1] >= y0 - pad)
        & (xy[..., 1] <= y1 + pad)
    )


def render(base, disp):
    """Frame where the RECT patch of ``base`` moved by ``disp`` (2,) px, background still."""
    h, w = base.shape
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    src = np.stack([gx - disp[0], gy - disp[1]], axis=-1)
    moving = in_rect(src)
    mx = np.where(moving, src[..., 0], gx).astype(np.float32)
    my = np.where(moving, src[..., 1], gy).astype(np.float32)
    return cv2.remap(base, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def sequence(n_frames=8, *, brightness=(), fog=(), fog_level=0.93, seed=0, width=320, height=240):
    """-> frames (list of uint8), displacement of the patch per frame (S, 2)."""
    base = texture(width, height, seed)
    rng = np.random.default_rng(seed + 1)
    frames, disps = [], []
    for t in range(n_frames):
        d = STEP * t
        img = render(base, d)
        if t in brightness:
            img = 0.6 * img + 45.0
        if t in fog:
            img = (1 - fog_level) * img + fog_level * 128.0 + rng.normal(0, 1.5, img.shape)
        frames.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
        disps.append(d)
    return frames, np.array(disps)


def truth(queries, disps):
    """(S, N, 2) true positions of frame-0 queries."""
    moving = in_rect(queries)
    return queries[None] + disps[:, None, :] * moving[None, :, None]


def clean_queries(width=320, height=240, step=12, margin=20):
    """Grid queries away from the patch edges (no occlusion) -> (N, 2), moving (N,) bool."""
    xs = np.arange(margin, width - margin + 1, step, dtype=float)
    ys = np.arange(margin, height - margin + 1, step, dtype=float)
    gx, gy = np.meshgrid(xs, ys)
    q = np.column_stack([gx.ravel(), gy.ravel()])
    inner = in_rect(q, (RECT[0] + 14, RECT[1] + 14, RECT[2] - 14, RECT[3] - 14))
    outer = ~in_rect(q, pad=22)
    keep = inner | outer
    return q[keep], inner[keep]


REAL = REAL_DATA


def _err(res, q, disps):
    return np.linalg.norm(res.xy - truth(q, disps), axis=2)


def test_clear_frames_subpixel_with_brightness_change():
    frames, disps = sequence(8, brightness=(3, 6))
    q, moving = clean_queries()
    calls = []
    res = make_tracker("klt").track(
        frames, q, progress=lambda done, total: calls.append((done, total))
    )
    assert calls == [(k, 7) for k in range(1, 8)]
    assert [row["frame"] for row in res.stats] == list(range(1, 8))
    err = _err(res, q, disps)
    assert res.xy.shape == (8, len(q), 2) and res.flags.dtype == np.uint8
    assert np.isfinite(err).mean() >= 0.9
    assert np.nanmedian(err[1:, moving]) <= 0.1  # moving patch, 0.41-0.73 px/frame
    assert np.nanmedian(err[1:, ~moving]) <= 0.1  # stable background
    assert np.nanpercentile(err[1:], 95) <= 0.3
    assert res.valid.mean() >= 0.9
    assert (res.quality[1:][res.valid[1:]] > 0.8).mean() > 0.9


def test_dense_fog_frame_recovered_and_interpolated():
    frames, disps = sequence(8, fog=(4,), fog_level=0.98)
    q, moving = clean_queries()
    res = make_tracker("klt").track(frames, q)
    err = _err(res, q, disps)
    # the fog frame is unusable as a whole: flagged, filled by interpolation
    assert (res.flags[4] & FLAG_UNSTABLE_FRAME).all()
    # ... known to be after the first two passes (too few points left to reach 30 %): the
    # recoveries and template searches, whose results would be discarded, are not run
    fog = res.stats[3]
    assert fog["frame"] == 4 and fog["unstable"] and fog["n_accepted"] < 0.3 * fog["n_alive"]
    assert fog["searches_skipped"]
    assert fog["n_recovered"] == fog["n_gap_recovered"] == fog["n_redetected"] == 0
    assert not any(row["searches_skipped"] for row in res.stats if row["frame"] != 4)
    assert (res.flags[4] & FLAG_INTERPOLATED).mean() >= 0.9
    assert np.nanmax(err[4]) <= 1.0
    # every textured point is found again afterwards
    assert np.isfinite(err[5:]).mean() >= 0.9
    assert np.nanmedian(err[5:, moving]) <= 0.1
    assert (res.flags[5:] & (FLAG_INTERPOLATED | FLAG_LOST)).any(axis=0).mean() <= 0.1


def test_patch_that_jumped_during_fog_found_again_by_template_search():
    """The moving patch stands still, then jumps 12 x 8 px while a frame is fogged: the
    prediction is 14 px off, beyond the LK passes' reach on this fine texture; the template
    search around the prediction finds every point of the patch again."""
    base = texture(sigma=1.0)
    rng = np.random.default_rng(1)
    jump = np.array([12.0, 8.0])
    frames, disps = [], []
    for t in range(8):
        d = np.zeros(2) if t < 5 else jump
        img = render(base, d)
        if t == 4:
            img = 0.02 * img + 0.98 * 128.0 + rng.normal(0, 1.5, img.shape)
        frames.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
        disps.append(d)
    disps = np.array(disps)
    q, moving = clean_queries()
    errs = {}
    for searches in (200, 0):
        res = make_tracker("klt", redetect_max=searches).track(frames, q)
        assert (res.flags[4] & FLAG_UNSTABLE_FRAME).all()
        errs[searches] = _err(res, q, disps)[5, moving]
        if searches:
            assert res.stats[4]["n_redetected"] == moving.sum()
    assert np.isfinite(errs[200]).all() and np.median(errs[200]) <= 0.05
    assert np.percentile(errs[200], 95) <= 0.2
    # without the template search the patch is lost
    assert not np.isfinite(errs[0]).any()


@pytest.mark.parametrize("fog_level", [0.85, 0.92])
def test_moderate_fog_frame_within_one_pixel(fog_level):
    frames, disps = sequence(7, fog=(3,), fog_level=fog_level)
    q, moving = clean_queries()
    res = make_tracker("klt").track(frames, q)
    err = _err(res, q, disps)
    assert np.isfinite(err[3]).mean() >= 0.9
    assert np.nanpercentile(err[3], 95) <= 1.0  # tracked or interpolated
    assert np.nanmedian(err[4:, moving]) <= 0.15  # no damage after the fog


def test_local_occlusion_interpolated_without_flagging_the_frame():
    frames, disps = sequence(7)
    q, moving = clean_queries()
    occluded = frames[3].copy()
    occluded[:, :100] = 128  # a grey bar hides the left part
    frames[3] = occluded
    res = make_tracker("klt").track(frames, q)
    err = _err(res, q, disps)
    hidden = q[:, 0] < 100 - 12
    assert not (res.flags[3] & FLAG_UNSTABLE_FRAME).any()
    assert (res.flags[3, hidden] & FLAG_INTERPOLATED).all()
    assert np.nanmax(err[3, hidden]) <= 1.0
    assert np.nanmedian(err[4:]) <= 0.1


def test_points_given_up_stay_flagged_lost():
    """A point hidden for good is given up after max_gap frames; its later frames have no
    position and say so (FLAG_LOST), like the frames before it was given up."""
    frames, _ = sequence(10)
    for f in frames[2:]:
        f[20:90, 20:110] = 128  # a snow patch from frame 2 on
    q = grid_queries(320, 240, 300, margin=12)
    hidden = (q[:, 0] > 40) & (q[:, 0] < 90) & (q[:, 1] > 40) & (q[:, 1] < 70)
    res = make_tracker("klt", max_gap=3).track(frames, q)
    assert hidden.sum() >= 5
    assert np.isnan(res.xy[2:, hidden]).all()
    assert (res.flags[2:, hidden] & FLAG_LOST).all()
    assert not (res.flags[:, ~hidden] & FLAG_UNSTABLE_FRAME).any()


def test_points_leaving_view_are_lost_not_invented():
    base = texture(320, 240, seed=5)
    frames = [np.clip(np.rint(render(base, np.zeros(2))), 0, 255).astype(np.uint8)] * 3
    frames = frames[:1] + [np.full((240, 320), 128, np.uint8)] * 2  # texture gone for good
    q = np.array([[160.0, 120.0], [200.0, 100.0], [-5.0, 10.0], [np.nan, 3.0]])
    res = make_tracker("klt").track(frames, q)
    assert np.isnan(res.xy[1:]).all()
    assert (res.flags[1:] & FLAG_LOST).all()
    assert (res.flags[:, 2:] & FLAG_LOST).all()  # queries outside / NaN


def _jumping_camera(n_frames=5, jump=(23.0, -17.0)):
    """Still fine texture seen by a camera that jumps by ``jump`` px at frame 2 and stays
    there (beyond the capture range of the LK passes on this texture) -> frames, offsets."""
    base = texture(400, 300, seed=3)
    offs = np.array([[0.0, 0.0] if t < 2 else jump for t in range(n_frames)])
    frames = []
    for d in offs:
        m = np.float32([[1, 0, d[0]], [0, 1, d[1]]])
        img = cv2.warpAffine(
            base, m, (400, 300), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT
        )
        frames.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
    return frames, offs


def test_camera_jump_followed_with_known_motion_or_found_again():
    frames, offs = _jumping_camera()
    q = grid_queries(400, 300, 150, margin=60)
    truth_xy = q[None] + offs[:, None]
    motion = np.repeat(np.eye(3)[None], len(frames), axis=0)
    motion[:, :2, 2] = offs + np.array([0.6, -0.4])  # as from stabilisation, 0.7 px off
    for kw in ({"motion": motion}, {}):
        res = make_tracker("klt").track(frames, q, **kw)
        err = np.linalg.norm(res.xy - truth_xy, axis=2)
        assert res.valid[2:].mean() >= 0.95  # measured 1.0
        assert np.nanmedian(err[2:]) <= 0.05  # measured 0.027 px
        # without the motion, the 29 px jump is found by the coarse template search
        assert res.stats[1]["reacquired"] == (not kw)
    # neither motion nor the search: the prediction is 29 px off and the points are lost
    blind = make_tracker("klt", global_motion=False).track(frames, q)
    assert blind.valid[2:].mean() <= 0.2  # measured 0.0
    with pytest.raises(InputError, match="motion"):
        make_tracker("klt").track(frames, q, motion=motion[:2])


def test_grid_queries_tracked_fraction():
    frames, disps = sequence(6, brightness=(2,))
    q = grid_queries(320, 240, 400, margin=16)
    res = make_tracker("klt").track(frames, q)
    occl = in_rect(q, pad=4) & ~in_rect(q, pad=-4)  # patch edges: occlusion zone
    err = _err(res, q, disps)[:, ~occl]
    assert (err[1:] <= 0.5).mean() >= 0.9


@pytest.mark.slow
@pytest.mark.real
def test_real_frames_stable_area_still_and_close_to_authors_pips():
    """First 5 weekly frames, the authors' 45x45 grid: after the residual-shift correction the
    stable-zone points must stay still (truth: no motion); the moving zone is compared with
    the authors' PIPs++ tracks (reported, loose)."""
    import pandas as pd

    gpd = pytest.importorskip("geopandas")
    shapely = pytest.importorskip("shapely")
    from timelapse_velocity.stable_motion import fit_stable_motion

    tracks = REAL / "authors_pips_tracks"
    if not tracks.exists():
        pytest.skip(f"real data absent: {REAL}")
    files = sorted((REAL / "images").glob("*.jpg"))[:5]
    frames = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    authors = np.stack(
        [np.loadtxt(tracks / f"m220606170502705_raw_points{k}.txt") for k in range(1, 6)]
    )
    ids = pd.read_csv(REAL / "authors_3d/tracked_coordinates_1.txt", sep="\t")
    zones = gpd.read_file(REAL / "zones_derived.gpkg", layer="zones")
    pts = shapely.points(ids["X"], ids["Y"])
    in_zone = {z: np.zeros(len(authors[0]), bool) for z in ("stable", "moving")}
    for _, row in zones.iterrows():
        in_zone[row["zone"]][ids["ID"].to_numpy()[shapely.contains(row.geometry, pts)]] = True
    stable, moving = in_zone["stable"], in_zone["moving"]

    res = make_tracker("klt").track(frames, authors[0])
    stats = {}
    for name, xy in (("klt", np.where(res.valid[..., None], res.xy, np.nan)), ("pips", authors)):
        corrected = fit_stable_motion(xy, stable, "shift").apply(xy)
        disp = np.linalg.norm(corrected - corrected[0], axis=2)
        stats[name] = (
            np.nanmedian(disp[1:, stable], axis=1),
            np.nanmedian(disp[1:, moving], axis=1),
        )
    print(
        "stable-zone median |displacement| px, KLT:",
        stats["klt"][0].round(2),
        "PIPs++:",
        stats["pips"][0].round(2),
    )
    print(
        "moving-zone median |displacement| px, KLT:",
        stats["klt"][1].round(2),
        "PIPs++:",
        stats["pips"][1].round(2),
    )
    print(
        "valid fraction stable / moving:",
        res.valid[1:, stable].mean(axis=1).round(2),
        res.valid[1:, moving].mean(axis=1).round(2),
    )
    assert (stats["klt"][0] <= 1.0).all()  # measured 0.28-0.44 px
    assert res.valid[1:, stable].mean() >= 0.6
    assert np.all(np.abs(stats["klt"][1] - stats["pips"][1]) <= 2.0)


def test_background_preparation_changes_nothing():
    """Frame t+1 read and normalised in a background thread (``prefetch``): the same tracks
    as in one thread; a bad frame still raises its error naming the frame."""
    frames, _ = sequence(8, brightness=(3,), fog=(5,))
    q, _ = clean_queries()
    a = make_tracker("klt", prefetch=True).track(frames, q)
    b = make_tracker("klt", prefetch=False).track(frames, q)
    assert np.array_equal(a.xy, b.xy, equal_nan=True)
    assert np.array_equal(a.flags, b.flags) and np.array_equal(a.quality, b.quality)
    bad = frames[:4] + [frames[4][:100]] + frames[5:]
    with pytest.raises(InputError, match="frame 4"):
        make_tracker("klt", prefetch=True).track(bad, q)
    import gc
    import threading
    import time

    gc.collect()  # the failed call's thread pool is gone
    deadline = time.time() + 5
    while (
        any(t.name.startswith("prepare") for t in threading.enumerate()) and time.time() < deadline
    ):
        time.sleep(0.05)
    assert not any(t.name.startswith("prepare") for t in threading.enumerate())


def test_one_tracker_runs_batches_at_once():
    """The track stage keeps one tracker per process; a Dask worker runs several batches in
    threads at once. Each call keeps its own frame-preparation thread: the same tracks as
    one call after the other."""
    from concurrent.futures import ThreadPoolExecutor

    q, _ = clean_queries()
    seqs = [sequence(16, brightness=(3,), seed=s)[0] for s in range(6)]
    tracker = make_tracker("klt", prefetch=True)
    alone = [tracker.track(f, q) for f in seqs]
    for _ in range(3):
        with ThreadPoolExecutor(3) as pool:
            together = list(pool.map(lambda f: tracker.track(f, q), seqs))
        for a, b in zip(alone, together):
            assert np.array_equal(a.xy, b.xy, equal_nan=True)
            assert np.array_equal(a.flags, b.flags)
            assert len(b.stats) == 15 and a.stats == b.stats  # each call's own counters


def test_klt_options_object_keywords_and_checks():
    """``KLTTracker(KLTOptions(...))``, keywords (as ``make_tracker`` passes them) or both
    give the same options; bad values are refused naming the option."""
    from timelapse_velocity.tracking.klt import DEFAULT_OPTIONS, KLTOptions, KLTTracker

    assert KLTTracker().options == KLTOptions() and DEFAULT_OPTIONS["win"] == 21
    a = KLTTracker(KLTOptions(win=25, max_gap=3))
    b = make_tracker("klt", win=25, max_gap=3)
    c = KLTTracker(KLTOptions(win=25), max_gap=3)
    assert a.options == b.options == c.options
    assert (a.options.win, a.options.max_gap, a.options.ncc_min) == (25, 3, 0.4)
    assert KLTOptions(win=20).win == 21  # an even window is made odd
    for bad, key in (
        ({"win": 1}, "win"),
        ({"lk_backend": "cuda"}, "lk_backend"),
        ({"normalize": "hist"}, "normalize"),
        ({"fb_max_px": 0}, "fb_max_px"),
        ({"min_frame_fraction": 1.5}, "min_frame_fraction"),
        ({"max_gap": 0}, "max_gap"),
        ({"threads": 2.5}, "threads"),
    ):
        with pytest.raises(InputError, match=key) as err:
            KLTOptions(**bad)
        assert err.value.key == f"tracking.{key}"
    with pytest.raises(InputError, match="no_such"):
        KLTTracker(KLTOptions(), no_such=1)
    with pytest.raises(InputError, match="KLTOptions"):
        KLTTracker({"win": 25})


def test_unusable_frames_treated_as_absent():
    """Two dense fog frames in a row (4, 5): in frame 6 the points last seen in frame 3 are
    followed by the anchored and chained passes from frame 3 (the last usable frame), as if
    the fog frames were not there, not left to the recoveries from frame 0; frames 4-5 are
    interpolated."""
    frames, disps = sequence(9, fog=(4, 5), fog_level=0.98)
    q, moving = clean_queries()
    res = make_tracker("klt").track(frames, q)
    assert (res.flags[4:6] & FLAG_UNSTABLE_FRAME).all()
    after = res.stats[5]
    assert after["frame"] == 6 and not after["unstable"]
    assert after["n_anchored"] + after["n_chained"] + after["n_coherent"] >= 0.9 * after["n_alive"]
    assert after["n_recovered"] == 0  # before: every point, from frame 0
    err = _err(res, q, disps)
    assert np.isfinite(err[6:]).mean() >= 0.95
    assert np.nanmedian(err[6:, moving]) <= 0.1 and np.nanmedian(err[6:, ~moving]) <= 0.1
    assert (res.flags[4:6] & FLAG_INTERPOLATED).mean() >= 0.9
    assert np.nanmax(err[4:6]) <= 1.5  # the patch moves 0.84 px a frame
