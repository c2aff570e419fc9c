"""Recipe of the PIPs++ official-code fixture (tests/fixtures/pips2_official/).

Weights, clip and queries are rebuilt from numpy ``default_rng`` seeds, so they do not
depend on the torch version: the official aharley/pips2 model and ours get the very same
numbers. Only numpy here (no torch), so a script outside the repo can import it next to
the official code.
"""

from __future__ import annotations

import math

import numpy as np

WEIGHT_SEED = 20230914
CLIP_SEED = 18
#: 128 px: the official code needs >= 2x2 cells on pyramid level 3 (H/64, W/64), it
#: divides by W-1 when sampling the correlation (NaN on 1-cell maps)
FRAMES, HEIGHT, WIDTH = 8, 128, 128
#: sub-pixel drift of the texture per frame, (dx, dy) px
DRIFT = (1.25, -0.6)
N_QUERIES = 8
ITERS = 4


def recipe_state_dict(names_shapes, seed: int = WEIGHT_SEED) -> dict[str, np.ndarray]:
    """[(name, shape), ...] in the official ``state_dict`` order -> {name: float32 array}.

    One ``default_rng(seed)`` draws the tensors one after another, scaled like the default
    PyTorch init: conv / linear weights and their biases uniform in +-1/sqrt(fan_in)
    (fan_in = in_channels * kernel size of the weight); 1-D weights without a conv / linear
    weight (norm layers) ones, their biases zeros; buffers: running_mean 0, running_var 1,
    num_batches_tracked 0. Drawn in float64, stored as float32 (like a real checkpoint).
    """
    shapes = {name: tuple(int(d) for d in shape) for name, shape in names_shapes}
    rng = np.random.default_rng(seed)
    out = {}
    for name, shape in shapes.items():
        stem, _, leaf = name.rpartition(".")
        weight_shape = shapes.get(f"{stem}.weight", ())
        if leaf in ("weight", "bias") and len(weight_shape) >= 2:
            fan_in = weight_shape[1] * math.prod(weight_shape[2:])
            bound = 1.0 / math.sqrt(fan_in)
            arr = rng.uniform(-bound, bound, size=shape)
        elif leaf in ("weight", "running_var"):
            arr = np.ones(shape)
        elif leaf in ("bias", "running_mean", "num_batches_tracked"):
            arr = np.zeros(shape)
        else:
            raise ValueError(f"recipe_state_dict: no rule for {name!r} {shape}")
        out[name] = arr.astype(np.int64 if leaf == "num_batches_tracked" else np.float32)
    return out


def drifting_clip(
    seed: int = CLIP_SEED,
    frames: int = FRAMES,
    height: int = HEIGHT,
    width: int = WIDTH,
    drift=DRIFT,
) -> np.ndarray:
    """(S, 3, H, W) float64 RGB in 7.5..247.5: a smooth random texture (32 plane waves of
    10-40 px wavelength, one colour weight each per channel) shifted by ``t * drift`` px in
    frame t, i.e. frame t at (x, y) equals frame 0 at (x - t*dx, y - t*dy)."""
    rng = np.random.default_rng(seed)
    k = 32
    wavelength = rng.uniform(10.0, 40.0, k)
    angle = rng.uniform(0.0, 2.0 * math.pi, k)
    phase = rng.uniform(0.0, 2.0 * math.pi, k)
    colour = rng.uniform(0.5, 1.0, (3, k)) / wavelength.size
    kx, ky = 2 * np.pi * np.cos(angle) / wavelength, 2 * np.pi * np.sin(angle) / wavelength
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    clip = np.empty((frames, 3, height, width))
    for t in range(frames):
        x, y = xx - t * drift[0], yy - t * drift[1]
        waves = np.cos(
            kx[:, None, None] * x + ky[:, None, None] * y + phase[:, None, None]
        )  # k, H, W
        clip[t] = (
            127.5 + 120.0 * np.tensordot(colour, waves, axes=1) / colour.sum(axis=1)[:, None, None]
        )
    return clip


def query_points(
    seed: int = CLIP_SEED, n: int = N_QUERIES, height: int = HEIGHT, width: int = WIDTH
) -> np.ndarray:
    """(N, 2) (x, y) px in frame 0: the two extreme pixel centres, then random points."""
    rng = np.random.default_rng(seed + 1)
    corners = np.array([[0.0, 0.0], [width - 1.0, height - 1.0]])
    inner = rng.uniform([0.0, 0.0], [width - 1.0, height - 1.0], (n - 2, 2))
    return np.concatenate([corners, inner])
