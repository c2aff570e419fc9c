"""PIPs++ model: official parameter layout, strict checkpoint loading, local correlation."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED  # tests/ is on sys.path

torch = pytest.importorskip("torch")
F = torch.nn.functional

from timelapse_velocity.errors import DependencyError, InputError  # noqa: E402
from timelapse_velocity.tracking.pips2.checkpoint import load_pips2, make_official_layout_checkpoint  # noqa: E402
from timelapse_velocity.tracking.pips2.model import (  # noqa: E402
    Pips2,
    feature_pyramid,
    flow_embedding,
    local_correlation,
    sample_features,
)

STATE_JSON = SHARED / "design" / "pips2_state_dict.json"


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Small tensors: one thread is faster than several on a shared CPU."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return make_official_layout_checkpoint(
        tmp_path_factory.mktemp("pips2") / "model-000200000.pth", seed=0
    )


def test_state_dict_layout():
    sd = Pips2().state_dict()
    assert len(sd) == 82
    assert sum(v.numel() for v in sd.values()) == 17_565_410
    assert sd["delta_block.first_block_conv.conv.weight"].shape == (128, 718, 3)
    assert sd["fnet.conv2.weight"].shape == (256, 416, 3, 3)
    if not STATE_JSON.is_file():
        pytest.skip(f"{STATE_JSON} absent: name/shape comparison skipped")
    ref = json.loads(STATE_JSON.read_text())
    assert {k: list(v.shape) for k, v in sd.items()} == ref


def test_checkpoint_loads_strictly(ckpt):
    model = load_pips2(ckpt)
    blob = torch.load(ckpt, weights_only=True)
    assert set(blob) == {"model_state_dict"}
    for k, v in model.state_dict().items():
        assert torch.equal(v, blob["model_state_dict"][k]), k
    assert not model.training


def test_checkpoint_module_prefix_is_stripped(ckpt, tmp_path):
    sd = torch.load(ckpt, weights_only=True)["model_state_dict"]
    p = tmp_path / "dp.pth"
    torch.save(
        {"module." + k: v for k, v in sd.items()}, p
    )  # bare state_dict with DataParallel prefix
    model = load_pips2(p)
    assert torch.equal(model.state_dict()["delta_block.dense.bias"], sd["delta_block.dense.bias"])


def test_checkpoint_missing_key_fails_clearly(ckpt, tmp_path):
    sd = torch.load(ckpt, weights_only=True)["model_state_dict"]
    del sd["delta_block.dense.weight"]
    sd["fnet.conv3.weight"] = torch.zeros(128, 256, 3, 3)
    p = tmp_path / "bad.pth"
    torch.save({"model_state_dict": sd}, p)
    with pytest.raises(InputError) as ei:
        load_pips2(p)
    msg = str(ei.value)
    assert "1 missing: delta_block.dense.weight" in msg
    assert "fnet.conv3.weight (128, 256, 3, 3) != (128, 256, 1, 1)" in msg
    assert "tracking.checkpoint" in msg and str(p) in msg


def test_forward_rejects_too_small_frames():
    with pytest.raises(ValueError, match="64"):
        Pips2()(torch.zeros(1, 2, 3, 56, 96), torch.zeros(1, 1, 2), iters=1)


def test_missing_file_is_dependency_error(tmp_path):
    p = tmp_path / "nope.pth"
    with pytest.raises(DependencyError) as ei:
        load_pips2(p)
    msg = str(ei.value)
    assert str(p) in msg and "tracking.checkpoint" in msg and "pips2" in msg


def test_weights_only_refuses_arbitrary_objects(ckpt, tmp_path):
    sd = torch.load(ckpt, weights_only=True)["model_state_dict"]
    p = tmp_path / "evil.pth"
    torch.save({"model_state_dict": sd, "args": argparse.Namespace(lr=1.0)}, p)
    with pytest.raises(InputError, match="weights-only"):
        load_pips2(p)


def _brute_force_corr(fmap, templates, xy, r=3):
    """Reference construction: full correlation volume, then grid_sample of the 7x7 window."""
    m, c, h, w = fmap.shape
    n, t = xy.shape[1], templates.shape[2]
    vol = torch.einsum("mntc,mchw->mnthw", templates, fmap) / math.sqrt(c)  # full volume
    d = torch.linspace(-r, r, 2 * r + 1, dtype=xy.dtype)
    delta = torch.stack(torch.meshgrid(d, d, indexing="ij"), dim=-1)  # reference order
    pts = xy.reshape(m * n, 1, 1, 2) + delta.view(1, 2 * r + 1, 2 * r + 1, 2)
    grid = torch.stack([2 * pts[..., 0] / (w - 1) - 1, 2 * pts[..., 1] / (h - 1) - 1], dim=-1)
    vol = vol.reshape(m * n, t, h, w)
    out = F.grid_sample(vol, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.reshape(m, n, t, -1)


def test_local_correlation_equals_full_volume():
    g = torch.Generator().manual_seed(3)
    fmap = torch.randn(2, 16, 9, 11, generator=g, dtype=torch.float64)
    templates = torch.randn(2, 6, 3, 16, generator=g, dtype=torch.float64)
    # inside, near / across the borders, integer positions and far outside
    xy = torch.tensor(
        [
            [[4.3, 5.7], [0.0, 0.0], [10.0, 8.0], [-1.5, 3.2], [10.9, -2.4], [30.0, 30.0]],
            [[2.5, 2.5], [7.0, 1.0], [5.25, 8.75], [-3.99, -3.99], [9.01, 4.0], [1.0, 7.5]],
        ],
        dtype=torch.float64,
    )
    for lvl, fm in enumerate(feature_pyramid(fmap, levels=2)):
        xl = xy / 2**lvl
        got = local_correlation(fm, templates, xl)
        want = _brute_force_corr(fm, templates, xl)
        assert got.shape == (2, 6, 3, 49)
        assert torch.allclose(got, want, atol=1e-5, rtol=0), (got - want).abs().max()
    # the window order is the reference's: index i*7+j <-> (dx = i-3, dy = j-3)
    one = torch.zeros(1, 1, 9, 11, dtype=torch.float64)
    one[0, 0, 4 + 2, 5 - 1] = 1.0  # x = 4 = 5 - 1, y = 6 = 4 + 2
    win = local_correlation(
        one,
        torch.ones(1, 1, 1, 1, dtype=torch.float64),
        torch.tensor([[[5.0, 4.0]]], dtype=torch.float64),
    )
    assert int(win[0, 0, 0].argmax()) == (-1 + 3) * 7 + (2 + 3)


def test_sample_features_is_bilinear_with_border_clamp():
    g = torch.Generator().manual_seed(1)
    fmap = torch.randn(3, 5, 6, 7, generator=g, dtype=torch.float64)
    xy = (
        torch.rand(3, 10, 2, generator=g, dtype=torch.float64)
        * torch.tensor([10.0, 9.0], dtype=torch.float64)
        - 2.0
    )
    got = sample_features(fmap, xy)
    grid = torch.stack([2 * xy[..., 0] / 6 - 1, 2 * xy[..., 1] / 5 - 1], -1)[:, :, None]
    want = F.grid_sample(fmap, grid, align_corners=True, padding_mode="border")[..., 0].permute(
        0, 2, 1
    )
    assert torch.allclose(got, want, atol=1e-10)


def test_flow_embedding_formula():
    flow = torch.tensor([[[2.0, -3.0]]])
    e = flow_embedding(flow)
    assert e.shape == (1, 1, 130)
    k = 7
    om = 1.0 / 10000 ** (k / 31)
    assert e[0, 0, k].item() == pytest.approx(math.sin(2.0 * om), abs=1e-6)
    assert e[0, 0, 32 + k].item() == pytest.approx(math.cos(2.0 * om), abs=1e-6)
    assert e[0, 0, 64 + k].item() == pytest.approx(math.sin(-3.0 * om), abs=1e-6)
    assert e[0, 0, 96 + k].item() == pytest.approx(math.cos(-3.0 * om), abs=1e-6)
    assert e[0, 0, 128:].tolist() == [2.0, -3.0]


def test_skip_growth_is_zero_padded_on_both_sides():
    block = Pips2().delta_block.basicblock_list[2]  # 128 -> 256
    for p in block.parameters():
        torch.nn.init.zeros_(p)
    x = torch.randn(2, 128, 5)
    y = block(x)
    assert torch.equal(y[:, 64:192], x)
    assert torch.count_nonzero(y[:, :64]) == 0 and torch.count_nonzero(y[:, 192:]) == 0


def test_forward_small_cpu(ckpt):
    model = load_pips2(ckpt)
    g = torch.Generator().manual_seed(0)
    rgbs = torch.rand(1, 4, 3, 64, 96, generator=g) * 255
    q = torch.rand(1, 8, 2, generator=g) * torch.tensor([95.0, 63.0])
    with torch.no_grad():
        out = model(rgbs, q, iters=2)
    assert out.shape == (1, 4, 8, 2)
    assert torch.isfinite(out).all()
    assert torch.equal(out[:, 0], q)
    assert (out[:, 1:] - q[:, None]).abs().max() > 0  # the update block moved the points


def test_forward_uses_local_correlation_like_full_volume(ckpt, monkeypatch):
    """End to end: swapping in the reference full-volume correlation changes nothing.

    float64, because instance norm over a few frames amplifies float32 rounding a lot."""
    model = load_pips2(ckpt).double()
    g = torch.Generator().manual_seed(5)
    rgbs = torch.rand(1, 3, 3, 64, 80, generator=g, dtype=torch.float64) * 255
    q = torch.rand(1, 5, 2, generator=g, dtype=torch.float64) * torch.tensor(
        [79.0, 63.0], dtype=torch.float64
    )
    with torch.no_grad():
        fast = model(rgbs, q, iters=2)

    def brute(pyramid, templates, coords, **_):
        s, n = coords.shape[:2]
        lv = [_brute_force_corr(fm, templates, coords / 2**i) for i, fm in enumerate(pyramid[:3])]
        # level 3 is 1x1 here (the reference would divide by W-1 = 0); keep the local values
        lv.append(local_correlation(pyramid[3], templates, coords / 8))
        return torch.stack(lv, dim=3).reshape(s, n, 588)

    monkeypatch.setattr(model, "correlations", brute)
    with torch.no_grad():
        slow = model(rgbs, q, iters=2)
    assert torch.allclose(fast, slow, atol=1e-6), (fast - slow).abs().max()


def test_tracker_gray_frames_resize_and_chaining(ckpt):
    from timelapse_velocity.tracking.pips2.tracker import DEMO, PAPER, Pips2Tracker

    assert PAPER == dict(S=19, N=2025, resolution="full") and DEMO["resolution"] == (512, 896)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (96, 128), dtype=np.uint8) for _ in range(5)]
    q = np.array([[10.0, 12.0], [80.5, 60.25], [120.0, 5.0]])
    tr = Pips2Tracker(ckpt, device="cpu", iters=1, resolution=(64, 96), clip_frames=3)
    calls = []
    res = tr.track(frames, q, progress=lambda d, t: calls.append((d, t)))
    assert res.xy.shape == (5, 3, 2) and np.isfinite(res.xy).all()
    assert np.array_equal(res.xy[0], q)
    assert np.all(res.quality == 1.0) and np.all(res.flags == 0)
    assert calls == [(3, 5), (5, 5)]
    with pytest.raises(InputError):
        tr.track([np.zeros((96, 128, 2), np.uint8)] * 2, q)
    with pytest.raises(InputError, match=r"tracking\.pips2\.resolution"):
        Pips2Tracker(ckpt, resolution=(32, 48))


def test_make_tracker_builds_pips2(ckpt):
    from timelapse_velocity.tracking import pips2
    from timelapse_velocity.tracking.base import Tracker, make_tracker

    tr = make_tracker("pips2", checkpoint=ckpt, device="cpu", iters=1)
    assert isinstance(tr, pips2.Pips2Tracker) and isinstance(tr, Tracker)
    assert tr.model.training is False and tr.device.type == "cpu"
    with pytest.raises(DependencyError, match="tracking.checkpoint"):
        make_tracker("pips2", checkpoint=Path(ckpt).with_name("absent.pth"))
