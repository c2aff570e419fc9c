"""Synthetic 2D-3D sets for resection tests: a random camera over terrain-like ground,
true pairs with pixel noise and outliers of two kinds (see :func:`outlier_scene`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from timelapse_velocity.camera import Camera

SIZES = ((1024, 768), (2048, 1536))


@dataclass
class ResectionScene:
    """camera: the truth. px (N, 2), xyz (N, 3): the pairs. inlier: (N,) bool, True for the
    pairs that fit ``camera`` (pixel noise only)."""

    camera: Camera
    px: np.ndarray
    xyz: np.ndarray
    inlier: np.ndarray


def _depth_field(rng, near_m, far_m):
    """Smooth range (m) over normalised image coords (s, r) in [0, 1]^2 (r = row): far at
    the top, near at the bottom, with hills and a valley: a terrain seen obliquely."""
    a = rng.uniform(0.5, 1.5, 3)
    ph = rng.uniform(0, 2 * np.pi, 3)

    def depth(s, r):
        base = np.log(far_m) + (np.log(near_m) - np.log(far_m)) * r ** rng.uniform(0.7, 1.3)
        bumps = 0.25 * (
            np.sin(a[0] * 6 * s + ph[0]) * np.cos(a[1] * 5 * r + ph[1])
            + 0.5 * np.sin(a[2] * 11 * (s + r) + ph[2])
        )
        return np.exp(base + bumps * (1 - 0.5 * r))

    return depth


def outlier_scene(
    seed: int,
    n: int = 1500,
    inlier_ratio: float = 0.2,
    noise_px: tuple[float, float] = (0.3, 0.5),
    pp_offset_rel: float = 0.0,
) -> ResectionScene:
    """A random camera (focal 600-3000 px, 1024x768 or 2048x1536, principal point at the
    centre, pitch -5..-25 deg, roll +-3 deg) seeing ground at 100-1500 m, ``n`` pairs of
    which ``inlier_ratio`` are true (noise ``noise_px`` range, px per axis) and the rest are
    outliers: half uniform in the image with random 3D points in the scene's box, half the
    hard kind: a pixel given the 3D point of the ground 15-150 px away in the image (what a
    nearest-point assignment gives sky, foreground or far-valley pixels).
    pp_offset_rel: the principal point lies off the centre by up to this share of the width
    in x and y."""
    rng = np.random.default_rng(seed)
    W, H = SIZES[int(rng.integers(0, 2))]
    f = float(rng.uniform(600, 3000))
    cam = Camera.from_pose(
        W,
        H,
        rng.uniform(-1e3, 1e3, 3) + [2.6e6, 1.1e6, 2.5e3],
        float(rng.uniform(0, 360)),
        float(rng.uniform(-25, -5)),
        float(rng.uniform(-3, 3)),
        f,
    )
    if pp_offset_rel:
        cam.K[:2, 2] += np.random.default_rng(seed + 20_000).uniform(-1, 1, 2) * pp_offset_rel * W
    near = float(rng.uniform(100, 300))
    far = float(rng.uniform(700, 1500))
    depth = _depth_field(rng, near, far)

    def ground(uv):
        return cam.C + cam.rays(uv) * depth(uv[:, 0] / W, uv[:, 1] / H)[:, None]

    n_in = int(round(inlier_ratio * n))
    n_out = n - n_in
    uv = np.column_stack([rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n)])
    xyz = ground(uv)
    px = uv.copy()
    sigma = rng.uniform(*noise_px)
    px[:n_in] += rng.normal(0, sigma, (n_in, 2))
    n_uni = n_out // 2
    lo, hi = xyz[:n_in].min(axis=0), xyz[:n_in].max(axis=0)
    s = slice(n_in, n_in + n_uni)
    xyz[s] = rng.uniform(lo, hi, (n_uni, 3))
    hard = slice(n_in + n_uni, n)
    ang = rng.uniform(0, 2 * np.pi, n - n_in - n_uni)
    d = rng.uniform(15, 150, n - n_in - n_uni)
    other = np.clip(
        uv[hard] + np.column_stack([np.cos(ang), np.sin(ang)]) * d[:, None], [0, 0], [W - 1, H - 1]
    )
    xyz[hard] = ground(other)
    inlier = np.zeros(n, bool)
    inlier[:n_in] = True
    order = rng.permutation(n)
    return ResectionScene(cam, px[order], xyz[order], inlier[order])


def perturbed_camera(cam: Camera, d_centre, d_angles, focal_factor: float) -> Camera:
    """``cam`` (no distortion, principal point at the centre) moved by ``d_centre`` (3,) m,
    turned by ``d_angles`` (azimuth, pitch, roll) deg, its focal length scaled."""
    az, pitch, roll = cam.angles
    da, dp, dr = d_angles
    return Camera.from_pose(
        cam.width,
        cam.height,
        cam.C + np.asarray(d_centre, float),
        az + da,
        pitch + dp,
        roll + dr,
        cam.focal_px * focal_factor,
    )


def approximate_camera(cam: Camera, seed: int) -> Camera:
    """``cam`` off by up to +-20 m, +-3 deg and +-8 % focal length."""
    rng = np.random.default_rng(seed + 10_000)
    d_centre = rng.uniform(-20, 20, 3)
    d_angles = (rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-3, 3))
    return perturbed_camera(cam, d_centre, d_angles, rng.uniform(0.92, 1.08))


def banded_scene(seed: int, *, dist=(0.02, 0.013), pp_offset=(19.5, 12.8), noise_px=0.15):
    """(truth Camera, pairs px (N, 2), xyz (N, 3), ground check px (M, 2), xyz (M, 3)).
    Pairs only in the lower 40 % of the image, in the left and right quarters."""
    W, H = 1024, 768
    rng = np.random.default_rng(seed)
    f = float(rng.uniform(700, 1000))
    cam = Camera.from_pose(
        W,
        H,
        np.array([2.6e6, 1.1e6, 2.5e3]) + rng.uniform(-500, 500, 3),
        float(rng.uniform(0, 360)),
        float(rng.uniform(-18, -8)),
        float(rng.uniform(-2, 2)),
        f,
    )
    cam.K[0, 2] += pp_offset[0]
    cam.K[1, 2] += pp_offset[1]
    cam.dist[:2] = dist
    depth = _depth_field(rng, float(rng.uniform(200, 300)), float(rng.uniform(400, 600)))

    def ground(uv):
        return cam.C + cam.rays(uv) * depth(uv[:, 0] / W, uv[:, 1] / H)[:, None]

    uv = np.column_stack([rng.uniform(0, W - 1, 6000), rng.uniform(0.6 * H, H - 1, 6000)])
    band = (uv[:, 0] < 0.25 * W) | (uv[:, 0] > 0.75 * W)
    uv = uv[band][:500]
    xyz = ground(uv)
    px = cam.project(xyz)[0] + rng.normal(0, noise_px, (len(uv), 2))
    gy, gx = np.mgrid[0.3 * H : H : 24, 8:W:24]
    g_uv = np.column_stack([gx.ravel(), gy.ravel()]).astype(float)
    g_xyz = ground(g_uv)
    return cam, px, xyz, cam.project(g_xyz)[0], g_xyz
