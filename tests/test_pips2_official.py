"""PIPs++ against the official aharley/pips2 code: trajectories stored in a fixture.

The fixture (tests/fixtures/pips2_official/, see its README) holds the official model's
trajectories after 4 iterations in float64 for weights, clip and queries rebuilt here from
numpy seeds (pips2_official_recipe.py). Weights are not stored.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pips2_official_recipe as recipe  # tests/ is on sys.path
import pytest
import torch

from timelapse_velocity.tracking.pips2.checkpoint import load_pips2
from timelapse_velocity.tracking.pips2.model import Pips2

FIXTURE = Path(__file__).parent / "fixtures" / "pips2_official" / "trajectories.npz"
#: px; float64 agreement measured 1.7e-10 px (float32 alone moves the official result 0.05 px)
TOLERANCE_PX = 1e-6


@pytest.fixture(scope="module")
def official():
    with np.load(FIXTURE) as f:
        return {k: f[k] for k in f.files}


def test_pips2_official_recipe_matches_fixture(official):
    """Our state_dict order is the official one (the recipe draws in that order) and the
    recipe rebuilds the clip and queries the official model was run on."""
    assert list(Pips2().state_dict()) == official["keys"].tolist()
    assert int(official["iters"]) == recipe.ITERS
    clip = recipe.drifting_clip()
    assert clip.shape == (recipe.FRAMES, 3, recipe.HEIGHT, recipe.WIDTH)
    np.testing.assert_allclose(clip[:, :, ::16, ::16], official["clip_probe"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(recipe.query_points(), official["queries"], rtol=0, atol=1e-12)
    # frame t is frame 0 moved by t * drift: exact on the overlap for a whole-pixel drift
    whole = recipe.drifting_clip(frames=3, drift=(3.0, -1.0))
    np.testing.assert_allclose(whole[2, :, :-2, 6:], whole[0, :, 2:, :-6], rtol=0, atol=1e-9)


def test_pips2_official_trajectories(official, tmp_path):
    """Recipe weights in the official checkpoint layout, loaded strictly by load_pips2, run
    in float64: the official trajectories to <= 1e-6 px (frame 0 locked to the queries)."""
    names_shapes = [(k, tuple(v.shape)) for k, v in Pips2().state_dict().items()]
    weights = recipe.recipe_state_dict(names_shapes)
    ckpt = tmp_path / "model-000000000.pth"
    torch.save({"model_state_dict": {k: torch.from_numpy(v) for k, v in weights.items()}}, ckpt)
    model = load_pips2(ckpt).double()
    ckpt.unlink()
    clip = torch.from_numpy(recipe.drifting_clip())[None]
    queries = torch.from_numpy(official["queries"])[None]
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            ours = model(clip, queries, iters=recipe.ITERS)[0].numpy()
    finally:
        torch.set_num_threads(old)
    want = official["trajs"]
    assert want.shape == ours.shape == (recipe.FRAMES, recipe.N_QUERIES, 2)
    assert np.abs(want - official["queries"][None]).max() > 5.0  # the fixture is not a no-op
    assert np.array_equal(ours[0], official["queries"])
    err = np.abs(ours - want).max()
    assert err <= TOLERANCE_PX, f"max |ours - official| = {err:.3g} px"
