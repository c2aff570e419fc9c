"""track_sequence (the library's tracking) on a small synthetic sequence with exact truth.

Scene: a 320x240 random texture seen by a shaking camera (frame s is the world shifted by
c_s px, sub-pixel); inside a fixed window of the world (the "moving zone") the ground moves
by s * V px. After stabilisation and shift correction, stable points stay where they were
in the reference frame and moving ones advance by s * V; in the raw frames both also carry
the camera shake c_s.
"""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest

from timelapse_velocity import SequenceOptions, track_sequence
from timelapse_velocity.errors import InputError
from timelapse_velocity.tracking import FLAG_LOST

W, H = 320, 240
SHAKE = np.array([[0.0, 0.0], [1.3, -0.7], [-0.8, 0.9], [2.1, 0.4], [0.6, -1.6], [-1.2, -0.3]])
V = np.array([0.9, 0.5])  # px per frame inside the window
WINDOW = (slice(60, 150), slice(170, 280))  # rows, columns of the moving ground


def _texture(seed):
    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.uniform(0, 255, (H + 80, W + 80)).astype(np.float32), (0, 0), 1.6)
    t = (t - t.mean()) / t.std() * 45 + 128
    return np.clip(t, 0, 255).astype(np.float32)


def _shift(img, d):
    m = np.float32([[1, 0, d[0]], [0, 1, d[1]]])
    return cv2.warpAffine(
        img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT
    )


@pytest.fixture(scope="module")
def scene():
    ground, mover = _texture(1), _texture(2)
    frames = []
    for s, c in enumerate(SHAKE):
        world = ground.copy()
        world[WINDOW] = _shift(mover, s * V)[WINDOW]
        frames.append(np.clip(_shift(world, c)[:H, :W], 0, 255).astype(np.uint8))
    moving = np.zeros((H, W), bool)
    moving[WINDOW] = True
    xs, ys = np.meshgrid(np.arange(30, 300, 16.0), np.arange(30, 215, 16.0))
    q = np.column_stack([xs.ravel(), ys.ravel()])
    inner = np.zeros((H, W), bool)
    inner[75:135, 185:265] = True  # well inside the window: no edge mixing
    far = cv2.dilate(moving.astype(np.uint8), np.ones((31, 31), np.uint8)) == 0
    return {
        "frames": frames,
        "moving": moving,
        "queries": q,
        "inner": inner[q[:, 1].astype(int), q[:, 0].astype(int)],
        "far": far[q[:, 1].astype(int), q[:, 0].astype(int)],
    }


def test_stable_points_still_and_moving_points_advance_in_the_reference_frame(scene):
    exclude = cv2.dilate(scene["moving"].astype(np.uint8), np.ones((21, 21), np.uint8)) > 0
    res = track_sequence(
        scene["frames"],
        queries=scene["queries"],
        mask=np.ones((H, W), bool),
        exclude=exclude,
        options=SequenceOptions(batch_frames=None),
    )
    assert res.homographies["ok"].all()
    np.testing.assert_array_equal(
        res.stable, ~exclude[scene["queries"][:, 1].astype(int), scene["queries"][:, 0].astype(int)]
    )
    # the queries inside exclude are the moving ground (the stable-motion correction's targets)
    first = res.tracks[res.tracks["frame"] == 0].sort_values("point_index")
    np.testing.assert_array_equal(
        first["image_zone"].astype(str).to_numpy(), np.where(res.stable, "stable", "moving")
    )
    xy, raw = res.positions(), res.positions(raw=True)
    S = len(SHAKE)
    assert xy.shape == (S, len(scene["queries"]), 2)
    far, inner = scene["far"], scene["inner"]
    assert far.sum() >= 60 and inner.sum() >= 12
    still = np.linalg.norm(xy[:, far] - scene["queries"][far], axis=2)
    adv = xy[:, inner] - scene["queries"][inner] - np.arange(S)[:, None, None] * V
    # raw frames: camera shake on top (frame s shows the world shifted by +c_s)
    raw_err = np.linalg.norm(raw[:, far] - scene["queries"][far] - SHAKE[:, None, :], axis=2)
    print(
        "stable points |x - x0| px: median",
        np.median(still).round(3),
        "max",
        still.max().round(3),
        "; moving points max |x - x0 - s V| px",
        np.abs(adv).max().round(3),
        "; raw max |x_raw - x0 - c_s| px",
        raw_err.max().round(3),
    )
    assert np.median(still) <= 0.03 and still.max() <= 0.15  # measured 0.017, 0.108
    assert np.abs(adv).max() <= 0.15  # measured 0.087
    assert raw_err.max() <= 0.2  # measured 0.126
    assert (res.column("flags")[:, far | inner] & FLAG_LOST == 0).all()
    assert res.column("valid")[:, far | inner].all()


def test_files_give_the_same_tracks_as_arrays_and_batches_restart_at_the_queries(scene, tmp_path):
    paths = []
    for i, f in enumerate(scene["frames"]):
        p = tmp_path / f"f{i}.png"
        cv2.imwrite(str(p), f)
        paths.append(p)
    stable = ~scene["moving"]
    opts = SequenceOptions(batch_frames=4)  # batches 0-3 and 3-5 (overlap 1)
    times = [
        "2020-10-18T12:00+02:00",
        "2020-10-25T12:00+01:00",
        "2020-11-01T11:00Z",
        "2020-11-08T12:00+01:00",
        "2020-11-15T12:00+01:00",
        "2020-11-22T11:00Z",
    ]
    common = dict(
        queries=scene["queries"],
        mask=np.ones((H, W), bool),
        exclude=scene["moving"],
        stable=stable,
        options=opts,
        points={"P1": (200.0, 100.0)},
    )
    a = track_sequence(scene["frames"], times=times, **common)
    got = a.tracks.groupby("frame")["time"].first()  # mixed offsets (DST): instants kept
    assert [t == pd.Timestamp(s) for t, s in zip(got, times)] == [True] * 6
    hours = got.diff().dt.total_seconds().to_numpy()[1:] / 3600
    np.testing.assert_array_equal(hours, [7 * 24 + 1] + [7 * 24] * 4)  # noon CEST -> CET
    b = track_sequence(paths, **common)
    cols = ["x", "y", "x_raw", "y_raw", "shift_x", "shift_y"]
    np.testing.assert_array_equal(a.tracks[cols].to_numpy(), b.tracks[cols].to_numpy())
    assert sorted(a.tracks["batch"].unique()) == [0, 1]
    assert sorted(a.tracks.loc[a.tracks["batch"] == 1, "frame"].unique()) == [3, 4, 5]
    np.testing.assert_allclose(a.positions(batch=1)[0], scene["queries"], atol=1e-6)
    # the named point (5x5 patch median) moves with the ground: 0.9, 0.5 px per frame
    p = a.positions(batch=0, kind="named")[:, 0]
    np.testing.assert_allclose(p - p[0], np.arange(4)[:, None] * V, atol=0.1)
    assert set(a.tracks.loc[a.tracks["kind"] == "named", "name"]) == {"P1"}


def test_bad_inputs_name_what_was_expected(scene):
    f = scene["frames"]
    with pytest.raises(InputError, match="at least 2 images"):
        track_sequence(f[:1])
    with pytest.raises(InputError, match="mask"):
        track_sequence(f[:2], mask=np.ones((10, 10), bool))
    with pytest.raises(InputError, match="one time per image"):
        track_sequence(f[:3], times=["2022-06-01T12:00Z"])
    with pytest.raises(InputError, match=r"stable \(N,\)"):
        track_sequence(f[:2], queries=scene["queries"], stable=np.ones(3, bool))


def test_klt_plus_pips2_fills_what_klt_gives_up_and_keeps_the_rest(scene, tmp_path):
    """The moving ground gets a new texture from frame 3 on: KLT gives its points up,
    ``klt+pips2`` carries them on (PIPs++ with seeded random weights: the plumbing, not the
    network's accuracy) and leaves every position KLT tracked as KLT alone gives it."""
    torch = pytest.importorskip("torch")
    from timelapse_velocity.tracking import FLAG_FILLED
    from timelapse_velocity.tracking.pips2.checkpoint import make_official_layout_checkpoint

    ckpt = make_official_layout_checkpoint(tmp_path / "model-000200000.pth", seed=0)
    frames = [f.copy() for f in scene["frames"]]
    other = np.clip(_texture(9)[:H, :W], 0, 255).astype(np.uint8)
    for f in frames[3:]:
        f[WINDOW] = other[WINDOW]
    common = dict(queries=scene["queries"], mask=np.ones((H, W), bool), exclude=scene["moving"])
    torch.set_num_threads(1)
    klt = track_sequence(frames, **common, options=SequenceOptions(batch_frames=None))
    both = track_sequence(
        frames,
        **common,
        options=SequenceOptions(
            method="klt+pips2",
            tracker_options={
                "checkpoint": ckpt,
                "device": "cpu",
                "pips2": {"iters": 1, "resolution": (64, 96)},
            },
            batch_frames=None,
        ),
    )
    lost = (klt.column("flags") & FLAG_LOST) > 0
    filled = (both.column("flags") & FLAG_FILLED) > 0
    assert lost[:, scene["inner"]].any(axis=0).mean() >= 0.5  # KLT gives most of them up
    np.testing.assert_array_equal(filled, lost)
    assert both.column("valid")[filled].all() and np.isfinite(both.positions()[filled]).all()
    assert (both.column("quality")[filled] == 0).all()
    kept = ~lost
    for col in ("x", "y", "quality", "match_sigma_px"):
        np.testing.assert_array_equal(both.column(col)[kept], klt.column(col)[kept])
    # a filled position's precision is that of its template matching nothing (NCC 0): the
    # weakest its point gets in any frame
    sigma = both.column("match_sigma_px")
    worst = np.broadcast_to(np.nanmax(np.where(kept, sigma, np.nan), axis=0), sigma.shape)
    assert (sigma[filled] >= worst[filled]).all()
