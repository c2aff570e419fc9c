"""Gap filling (``tracking/gap_fill.py``): a primary tracker's unobserved frames from a second
tracker's motion, joined onto the primary's positions."""

from __future__ import annotations

import numpy as np
import pytest
from test_tracking_klt import RECT, clean_queries, in_rect, sequence, texture, truth

from timelapse_velocity.errors import InputError
from timelapse_velocity.tracking import (
    FLAG_FILLED,
    FLAG_INTERPOLATED,
    FLAG_LOST,
    TrackResult,
    make_tracker,
)
from timelapse_velocity.tracking.gap_fill import GapFillTracker, fill_gaps
from timelapse_velocity.tracking.klt import KLTTracker

S, N = 12, 40


def _moving_truth(seed=0):
    """(S, N, 2) px: points drifting 0.3-1.5 px per frame with a slowly turning direction."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(50, 500, (N, 2))
    speed = rng.uniform(0.3, 1.5, N)
    angle = rng.uniform(0, 2 * np.pi, N)[None] + 0.05 * np.arange(S)[:, None]
    step = speed[None, :, None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    return start[None] + np.concatenate([np.zeros((1, N, 2)), np.cumsum(step[1:], 0)])


def _primary(xy_true, rng):
    """Observed with 0.02 px noise but: points 0-9 without a position in frames 4-6 (NaN,
    found again in frame 7), points 10-19 lost from frame 8 on (NaN), points 20-24
    interpolated in frames 4-6."""
    xy = xy_true + rng.normal(0, 0.02, xy_true.shape)
    flags = np.zeros((S, N), np.uint8)
    xy[4:7, :10] = np.nan
    flags[4:7, :10] = FLAG_LOST
    for t in (4, 5, 6):
        w = (t - 3) / 4
        xy[t, 20:25] = (1 - w) * xy[3, 20:25] + w * xy[7, 20:25]
        flags[t, 20:25] = FLAG_INTERPOLATED
    xy[8:, 10:20] = np.nan
    flags[8:, 10:20] = FLAG_LOST
    quality = np.where(flags == 0, 0.9, 0.0).astype(np.float32)
    return TrackResult(xy, quality, flags)


def test_filled_frames_follow_the_secondary_motion_without_its_offset_or_drift():
    rng = np.random.default_rng(1)
    xy_true = _moving_truth()
    primary = _primary(xy_true, rng)
    # secondary: a constant 3 px offset per point plus a drift of 0.2 px per frame (a tracker
    # whose positions wander, e.g. a template carried through many frames), 0.02 px noise
    offset = rng.uniform(-3, 3, (1, N, 2))
    drift = 0.2 * np.arange(S)[:, None, None] * np.array([1.0, -0.5])
    sec_xy = xy_true + offset + drift + rng.normal(0, 0.02, xy_true.shape)
    sec_xy[10, 30] = np.nan  # the secondary lost point 30 in frame 10
    secondary = TrackResult(sec_xy, np.ones((S, N)), np.zeros((S, N)))
    out = fill_gaps(primary, secondary)

    kept = np.isfinite(primary.xy).all(axis=2)  # observed or interpolated
    assert np.array_equal(out.xy[kept], primary.xy[kept])
    assert np.array_equal(out.flags[kept], primary.flags[kept])
    filled = (out.flags & FLAG_FILLED) > 0
    assert np.array_equal(filled, ~kept) and filled.sum() == 10 * 3 + 10 * 4
    assert not (out.flags[filled] & (FLAG_INTERPOLATED | FLAG_LOST)).any()
    assert np.all(out.quality[filled] == 0) and not out.valid[filled].any()
    err = np.linalg.norm(out.xy - xy_true, axis=2)
    # inside a gap the drift is interpolated away: noise only (3 x 0.02 px, 4 sigma)
    assert err[4:7, :10].max() <= 0.15
    # after the last observation the offset is held: the drift since then remains
    # (0.2 x 1.118 px per frame), nothing else
    since = np.arange(S)[8:, None] - 7
    expected = 0.2 * np.hypot(1.0, 0.5) * since
    assert np.abs(err[8:, 10:20] - expected).max() <= 0.15
    # a position filled at the offset of the last observation only would carry the drift
    held = np.linalg.norm(
        sec_xy[4:7, :10] + (primary.xy[3, :10] - sec_xy[3, :10]) - xy_true[4:7, :10], axis=2
    )
    assert held.min() >= 0.1


def test_secondary_without_a_position_keeps_the_primary():
    rng = np.random.default_rng(2)
    xy_true = _moving_truth(2)
    primary = _primary(xy_true, rng)
    sec_xy = xy_true.copy()
    sec_xy[9:, 12] = np.nan
    out = fill_gaps(primary, TrackResult(sec_xy, np.ones((S, N)), np.zeros((S, N))))
    assert np.isnan(out.xy[9:, 12]).all() and (out.flags[9:, 12] == FLAG_LOST).all()
    assert (out.flags[8, 12] & FLAG_FILLED) and np.allclose(out.xy[8, 12], xy_true[8, 12], atol=0.1)


def test_mismatched_tracks_are_refused_with_their_shapes():
    a = TrackResult(np.zeros((3, 4, 2)), np.zeros((3, 4)), np.zeros((3, 4)))
    b = TrackResult(np.zeros((3, 5, 2)), np.zeros((3, 5)), np.zeros((3, 5)))
    with pytest.raises(InputError, match=r"\(3, 4, 2\) and \(3, 5, 2\)"):
        fill_gaps(a, b)


class _TruthTracker:
    """A secondary that knows where the points are (with a constant 2.5 px offset); it
    records the queries it was given."""

    def __init__(self, xy):
        self.xy, self.queries = xy, None

    def track(self, frames, queries, *, progress=None):
        self.queries = queries
        for t in range(1, len(frames)):
            if progress is not None:
                progress(t, len(frames) - 1)
        rows = [int(np.argmin(np.linalg.norm(self.xy[0] - q, axis=1))) for q in queries]
        xy = self.xy[:, rows] + np.array([2.5, -1.5])
        xy[0] = queries
        return TrackResult(xy, np.ones(xy.shape[:2]), np.zeros(xy.shape[:2]))


def test_klt_filled_where_the_moving_patch_changes_appearance():
    """The moving patch gets a new texture from frame 5 on (fresh snow): KLT gives its
    points up; the filled tracks follow the patch within 0.1 px, the rest untouched."""
    frames, disps = sequence(8)
    other = texture(seed=7)
    for t in range(5, 8):
        patch = in_rect(np.stack(np.meshgrid(np.arange(320.0), np.arange(240.0)), -1))
        frames[t] = np.where(patch, np.clip(other, 0, 255).astype(np.uint8), frames[t])
    q, moving = clean_queries()
    xy_true = truth(q, disps)
    klt = make_tracker("klt")
    alone = klt.track(frames, q)
    calls = []
    secondary = _TruthTracker(xy_true)
    tracker = GapFillTracker(klt, secondary)
    res = tracker.track(frames, q, progress=lambda d, t: calls.append((d, t)))
    # only the points KLT left without a position somewhere went to the secondary
    gone = ~np.isfinite(alone.xy).all(axis=2).all(axis=0)
    np.testing.assert_array_equal(secondary.queries, q[gone])
    assert calls[-1] == (14, 14) and [c[0] for c in calls] == sorted(c[0] for c in calls)
    assert tracker.match_window == klt.match_window and tracker.thread_safe is False
    lost = ~alone.valid[7] & moving
    assert lost.mean() >= 0.5 * moving.mean()  # KLT alone loses most of the patch's points
    err = np.linalg.norm(res.xy - xy_true, axis=2)
    assert np.isfinite(res.xy).all()
    assert np.median(err[5:, lost]) <= 0.1 and err[5:, lost].max() <= 0.5
    assert np.array_equal(res.xy[alone.valid], alone.xy[alone.valid])
    assert RECT[0] < q[lost, 0].min()  # the filled points are the patch's
    # nothing to fill: the secondary is not run
    calls.clear()
    quiet = _TruthTracker(xy_true)
    GapFillTracker(klt, quiet).track(frames[:4], q[~gone], progress=lambda d, t: calls.append(d))
    assert quiet.queries is None and calls[-1] == 2


def test_klt_plus_pips2_from_the_registry(tmp_path):
    torch = pytest.importorskip("torch")
    from timelapse_velocity.tracking.pips2.checkpoint import make_official_layout_checkpoint
    from timelapse_velocity.tracking.pips2.tracker import Pips2Tracker

    ckpt = make_official_layout_checkpoint(tmp_path / "model-000200000.pth", seed=0)
    torch.set_num_threads(1)
    frames, _ = sequence(4, width=128, height=96)
    q = np.array([[40.0, 40.0], [64.0, 50.0], [90.0, 30.0]])
    tr = make_tracker(
        "klt+pips2", checkpoint=ckpt, device="cpu", pips2={"iters": 1, "resolution": (64, 96)}
    )
    assert isinstance(tr, GapFillTracker)
    assert tr.version == f"fill:{KLTTracker.version}+{Pips2Tracker.version}"
    res = tr.track(frames, q)
    alone = make_tracker("klt").track(frames, q)
    assert np.array_equal(res.xy[alone.valid], alone.xy[alone.valid])
    assert res.xy.shape == (4, 3, 2)


def test_pips2_gives_a_point_the_same_track_with_fewer_queries(tmp_path):
    """Why the secondary may be given only the points to fill: PIPs++ tracks each query on
    its own (the same positions to the bit with a third of the queries)."""
    torch = pytest.importorskip("torch")
    from timelapse_velocity.tracking.pips2.checkpoint import make_official_layout_checkpoint

    ckpt = make_official_layout_checkpoint(tmp_path / "model-000200000.pth", seed=0)
    torch.set_num_threads(1)
    frames, _ = sequence(5, width=160, height=128)
    q = np.random.default_rng(0).uniform(20, 120, (40, 2))
    tr = make_tracker("pips2", checkpoint=ckpt, device="cpu", iters=2, resolution=(64, 96))
    np.testing.assert_array_equal(tr.track(frames, q).xy[:, ::3], tr.track(frames, q[::3]).xy)


@pytest.mark.slow
def test_track_stage_with_klt_plus_pips2_from_project_toml(sample_dir, tmp_path):
    """``method = "klt+pips2"`` and ``[tracking.pips2]`` read from project.toml, through the
    track stage on the sample scene (PIPs++ with seeded random weights at 96x128: the
    plumbing): every grid position KLT gave is the default run's, the rest are filled."""
    import shutil

    pytest.importorskip("torch")
    import pandas as pd

    from timelapse_velocity.config import load_project
    from timelapse_velocity.pipeline import run
    from timelapse_velocity.tracking.pips2.checkpoint import make_official_layout_checkpoint

    ckpt = make_official_layout_checkpoint(tmp_path / "model-000200000.pth", seed=0)
    tracks = {}
    for method in ("klt", "klt+pips2"):
        d = tmp_path / method
        shutil.copytree(sample_dir, d, ignore=shutil.ignore_patterns("out"))
        toml = d / "project.toml"
        text = toml.read_text()
        assert '[tracking]\nmethod = "klt"' in text
        if method != "klt":
            text = text.replace(
                '[tracking]\nmethod = "klt"',
                f'[tracking]\nmethod = "{method}"\ncheckpoint = "{ckpt}"\ndevice = "cpu"',
            )
            text += "\n[tracking.pips2]\niters = 1\nresolution = [96, 128]\n"
        toml.write_text(text)
        project = load_project(toml)
        run(project, until="track")
        t = pd.read_parquet(project.output_dir / "work" / "tracks.parquet")
        tracks[method] = t[t["kind"] == "grid"].sort_values(["batch", "track_id", "frame"])
    klt, both = (tracks[m].reset_index(drop=True) for m in ("klt", "klt+pips2"))
    filled = (both["flags"] & FLAG_FILLED) > 0
    lost = (klt["flags"] & FLAG_LOST) > 0
    assert lost.sum() >= 100 and (filled == lost).all()  # measured 1058 grid rows
    assert both.loc[filled, "valid"].all() and (both.loc[filled, "quality"] == 0).all()
    for col in ("x", "y", "x_raw", "y_raw", "quality", "match_sigma_px"):
        np.testing.assert_array_equal(both.loc[~filled, col], klt.loc[~filled, col])
