"""PIPs++ network (Zheng et al. 2023) with the parameter layout of the official checkpoint.

Own implementation of the official code (aharley/pips2, MIT). The state_dict has 82
tensors / 17,565,410 parameters and loads the official ``reference_model/model-*.pth``
strictly. ``tests/test_pips2_official.py`` checks the forward pass against trajectories of
the official code itself (fixture in ``tests/fixtures/pips2_official/``): equal to ~1e-10 px
in float64.

Differences to the reference that do not change the numbers:

* the correlation is sampled from local 8x8 integer patches around each estimate (one
  bilinear 7x7 window per pyramid level), never from a full S x N x H/8 x W/8 volume, so
  memory grows with S * N * 196 instead of S * N * H * W;
* frames go through the encoder in chunks (instance norm is per image, so this is exact);
* it runs on CPU and CUDA (the device follows the module's parameters).

Pixel convention: ``(x, y)`` = (column, row), origin at the centre of the top-left pixel.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

STRIDE = 8
LATENT_DIM = 128
CORR_LEVELS = 4
CORR_RADIUS = 3
#: smallest frame side (px): level 3 of the pyramid must hold at least one cell
MIN_SIZE = STRIDE * 2 ** (4 - 1)
#: 4 levels * 7 * 7 values per template
CORR_PER_TEMPLATE = CORR_LEVELS * (2 * CORR_RADIUS + 1) ** 2
#: three templates (frame 0, t-2, t-4) + 128 sin/cos flow channels + 2 raw flow values
DELTA_IN_CHANNELS = 3 * CORR_PER_TEMPLATE + LATENT_DIM + 2


# ----------------------------------------------------------------------------- encoder
class _ResBlock2d(nn.Module):
    """conv3x3-IN-ReLU-conv3x3-IN-ReLU with a 1x1 strided conv + IN skip when stride > 1."""

    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.norm1 = nn.InstanceNorm2d(c_out)
        self.norm2 = nn.InstanceNorm2d(c_out)
        if stride == 1:
            self.downsample = None
        else:
            self.downsample = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride=stride), nn.InstanceNorm2d(c_out)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)), inplace=True)
        y = F.relu(self.norm2(self.conv2(y)), inplace=True)
        if self.downsample is not None:
            x = self.downsample(x)
        return F.relu(x + y, inplace=True)


class BasicEncoder(nn.Module):
    """(B, 3, H, W) normalised RGB -> (B, 128, H//8, W//8) features (instance norm, no affine)."""

    def __init__(self, output_dim: int = LATENT_DIM, stride: int = STRIDE):
        super().__init__()
        self.stride = stride
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3)
        self.norm1 = nn.InstanceNorm2d(64)
        widths = [(64, 64, 1), (64, 96, 2), (96, 128, 2), (128, 128, 2)]
        for i, (c_in, c_out, s) in enumerate(widths, start=1):
            setattr(
                self,
                f"layer{i}",
                nn.Sequential(_ResBlock2d(c_in, c_out, s), _ResBlock2d(c_out, c_out, 1)),
            )
        self.conv2 = nn.Conv2d(64 + 96 + 128 + 128, output_dim * 2, 3, padding=1)
        self.norm2 = nn.InstanceNorm2d(output_dim * 2)
        self.conv3 = nn.Conv2d(output_dim * 2, output_dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h8, w8 = x.shape[-2] // self.stride, x.shape[-1] // self.stride
        x = F.relu(self.norm1(self.conv1(x)), inplace=True)
        a = self.layer1(x)
        del x
        b = self.layer2(a)
        c = self.layer3(b)
        d = self.layer4(c)
        cat = torch.cat(
            [F.interpolate(t, (h8, w8), mode="bilinear", align_corners=True) for t in (a, b, c, d)],
            dim=1,
        )
        del a, b, c, d
        x = F.relu(self.norm2(self.conv2(cat)), inplace=True)
        return self.conv3(x)


# ----------------------------------------------------------------------- update block
class _Conv1dSame(nn.Module):
    """Conv1d (stride 1, odd kernel) with zero 'same' padding; parameters under ``.conv``."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int = 3):
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, kernel_size)
        self.pad = ((kernel_size - 1) // 2, kernel_size - 1 - (kernel_size - 1) // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.pad(x, self.pad))


class _PreActBlock1d(nn.Module):
    """Pre-activation residual block over time: [IN-ReLU]-conv-IN-ReLU-conv + zero-padded skip."""

    def __init__(self, c_in: int, c_out: int, first: bool):
        super().__init__()
        self.c_in, self.c_out, self.first = c_in, c_out, first
        self.norm1 = nn.InstanceNorm1d(c_in)
        self.conv1 = _Conv1dSame(c_in, c_out)
        self.norm2 = nn.InstanceNorm1d(c_out)
        self.conv2 = _Conv1dSame(c_out, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = x if self.first else F.relu(self.norm1(x))
        out = self.conv2(F.relu(self.norm2(self.conv1(out))))
        skip = x
        if self.c_out != self.c_in:
            grow = self.c_out - self.c_in
            # channel growth: zeros split before / after the existing channels
            skip = F.pad(x, (0, 0, grow // 2, grow - grow // 2))
        return out + skip


class DeltaBlock(nn.Module):
    """(B*N, S, 588) correlations + (B*N, S, 2) flows (stride-8 units) -> (B*N, S, 2) updates."""

    def __init__(self, in_channels: int = DELTA_IN_CHANNELS, base: int = 128, n_blocks: int = 8):
        super().__init__()
        self.first_block_conv = _Conv1dSame(in_channels, base)
        blocks = []
        c_out = base
        for i in range(n_blocks):
            if i == 0:
                c_in = c_out = base
            else:
                c_in = base * 2 ** ((i - 1) // 2)
                c_out = 2 * c_in if i % 2 == 0 else c_in
            blocks.append(_PreActBlock1d(c_in, c_out, first=(i == 0)))
        self.basicblock_list = nn.ModuleList(blocks)
        self.dense = nn.Linear(c_out, 2)

    def forward(self, fcorr: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
        x = torch.cat([fcorr, flow_embedding(flow)], dim=2).permute(0, 2, 1)
        out = F.relu(self.first_block_conv(x))
        for block in self.basicblock_list:
            out = block(out)
        out = F.relu(out).permute(0, 2, 1)
        return self.dense(out)


def flow_embedding(
    flow: torch.Tensor, channels: int = LATENT_DIM, temperature: float = 10000.0
) -> torch.Tensor:
    """(B, S, 2) flow -> (B, S, channels + 2): [sin x, cos x, sin y, cos y] (channels/4 each,
    ``omega_k = 1 / temperature^(k / (channels/4 - 1))``) followed by the raw (x, y)."""
    q = channels // 4
    k = torch.arange(q, device=flow.device, dtype=flow.dtype) / (q - 1)
    omega = 1.0 / (temperature**k)
    x = flow[..., 0:1] * omega
    y = flow[..., 1:2] * omega
    return torch.cat([x.sin(), x.cos(), y.sin(), y.cos(), flow], dim=-1)


# ----------------------------------------------------------------------- sampling
def sample_features(fmap: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear features at sub-pixel positions with edge clamping (reference semantics).

    fmap: (M, C, H, W); xy: (M, N, 2) in feature pixels -> (M, N, C). Corner indices are
    clamped to the map while the weights are not, i.e. border padding outside the map.
    """
    m, c, h, w = fmap.shape
    flat = fmap.permute(0, 2, 3, 1).reshape(m * h * w, c)
    return _sample_flat(flat, h, w, torch.arange(m, device=xy.device), xy)


def _sample_flat(flat, h: int, w: int, frames: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """:func:`sample_features` on a channels-last map ``flat`` (F*H*W, C); row ``i`` of
    ``xy`` (M, N, 2) is sampled in frame ``frames[i]`` -> (M, N, C)."""
    m, n, _ = xy.shape
    x, y = xy[..., 0], xy[..., 1]
    x0f, y0f = torch.floor(x), torch.floor(y)
    wx1, wy1 = (x - x0f).unsqueeze(-1), (y - y0f).unsqueeze(-1)
    x0, y0 = x0f.long(), y0f.long()
    base = (frames.to(xy.device).long() * (h * w)).view(m, 1)
    xs = (x0.clamp(0, w - 1), (x0 + 1).clamp(0, w - 1))
    ys = (y0.clamp(0, h - 1), (y0 + 1).clamp(0, h - 1))

    def at(yi, xi):
        return flat.index_select(0, (base + yi * w + xi).reshape(-1)).view(m, n, -1)

    top = torch.lerp(at(ys[0], xs[0]), at(ys[0], xs[1]), wx1)
    bottom = torch.lerp(at(ys[1], xs[0]), at(ys[1], xs[1]), wx1)
    return torch.lerp(top, bottom, wy1)


def local_correlation(
    fmap: torch.Tensor, templates: torch.Tensor, xy: torch.Tensor, radius: int = CORR_RADIUS
) -> torch.Tensor:
    """Correlation of templates with a (2r+1)^2 window around each position, no full volume.

    fmap: (M, C, H, W) one pyramid level; templates: (M, N, T, C); xy: (M, N, 2) centre in
    this level's pixels. Returns (M, N, T, (2r+1)^2) with ``<template, f(xy + d)> / sqrt(C)``
    where ``f`` is bilinear with zero padding outside the map (grid_sample,
    align_corners=True). Window index ``i*(2r+1)+j`` holds offset ``dx = i-r, dy = j-r``
    (the order of the reference, whose meshgrid puts the y offsets in the x slot).
    """
    m, c, h, w = fmap.shape
    flat = fmap.permute(0, 2, 3, 1).reshape(m * h * w, c)
    return _local_correlation_flat(flat, h, w, templates, xy, radius)


def _local_correlation_flat(flat, h: int, w: int, templates, xy, radius: int = CORR_RADIUS):
    """:func:`local_correlation` on a channels-last map ``flat`` (M*H*W, C).

    Dot products with the (2r+2)^2 integer pixels of the patch around each estimate, then
    one bilinear blend with the shared fractional weights (exact by linearity; pixels
    outside the map count as zero features).
    """
    m, n, _ = xy.shape
    c, t = flat.shape[1], templates.shape[2]
    k = 2 * radius + 2
    x0f, y0f = torch.floor(xy[..., 0]), torch.floor(xy[..., 1])
    fx, fy = xy[..., 0] - x0f, xy[..., 1] - y0f  # M, N
    off = torch.arange(-radius, radius + 2, device=xy.device)
    px = x0f.long().unsqueeze(-1) + off  # M, N, k
    py = y0f.long().unsqueeze(-1) + off
    inside = ((py >= 0) & (py < h)).unsqueeze(-1) & ((px >= 0) & (px < w)).unsqueeze(
        -2
    )  # M,N,ky,kx
    base = (torch.arange(m, device=xy.device) * (h * w)).view(m, 1, 1, 1)
    idx = (
        base + py.clamp(0, h - 1).unsqueeze(-1) * w + px.clamp(0, w - 1).unsqueeze(-2)
    )  # M,N,ky,kx
    patch = flat.index_select(0, idx.reshape(-1)).view(m, n, k * k, c)
    dots = torch.matmul(templates, patch.transpose(-1, -2))  # M, N, T, k*k
    dots = (dots * (inside.view(m, n, 1, k * k).to(dots.dtype) / math.sqrt(c))).view(m, n, t, k, k)
    fx = fx[:, :, None, None, None]
    fy = fy[:, :, None, None, None]
    top = torch.lerp(dots[..., :-1, :-1], dots[..., :-1, 1:], fx)
    bottom = torch.lerp(dots[..., 1:, :-1], dots[..., 1:, 1:], fx)
    win = torch.lerp(top, bottom, fy)  # M, N, T, 2r+1 (y), 2r+1 (x)
    # reference order: outer index = x offset, inner = y offset
    return win.transpose(-1, -2).reshape(m, n, t, (2 * radius + 1) ** 2)


def feature_pyramid(fmaps: torch.Tensor, levels: int = CORR_LEVELS) -> list[torch.Tensor]:
    """(M, C, H, W) -> list of ``levels`` maps, each average-pooled x2 from the previous."""
    pyr = [fmaps]
    for _ in range(levels - 1):
        pyr.append(F.avg_pool2d(pyr[-1], 2, stride=2).contiguous(memory_format=torch.channels_last))
    return pyr


# ----------------------------------------------------------------------------- model
class Pips2(nn.Module):
    """PIPs++ point tracker. ``forward(rgbs, queries) -> tracks``; see :meth:`forward`.

    chunk_frames: frames per encoder call (None: about 2 Mpx per call); chunk_points:
    points per correlation / update-block call (bounds the working memory; exact).
    """

    def __init__(self, *, chunk_frames: int | None = None, chunk_points: int = 256):
        super().__init__()
        self.stride = STRIDE
        self.fnet = BasicEncoder(LATENT_DIM, STRIDE)
        self.delta_block = DeltaBlock()
        self.norm = nn.GroupNorm(1, LATENT_DIM)  # in the checkpoint, unused by the reference
        self.chunk_frames = chunk_frames
        self.chunk_points = chunk_points

    # -- pieces -------------------------------------------------------------------
    def encode(self, rgbs: torch.Tensor, chunk_frames: int | None = None) -> torch.Tensor:
        """(S, 3, H, W) RGB 0..255 -> (S, 128, H//8, W//8) features, ``chunk_frames`` at a time."""
        s, _, h, w = rgbs.shape
        if chunk_frames is None:
            chunk_frames = self.chunk_frames or max(1, int(2_000_000 // max(h * w, 1)))
        par = next(self.parameters())
        # stored channels-last, so that the correlation's flat (S*h*w, C) view needs no copy
        out = torch.empty(
            s, h // self.stride, w // self.stride, LATENT_DIM, device=par.device, dtype=par.dtype
        )
        for i in range(0, s, chunk_frames):
            x = rgbs[i : i + chunk_frames].to(par.device, par.dtype)
            out[i : i + chunk_frames] = self.fnet(2.0 * (x / 255.0) - 1.0).permute(0, 2, 3, 1)
        return out.permute(0, 3, 1, 2)

    @staticmethod
    def channels_last(pyramid: list[torch.Tensor]) -> list[tuple[torch.Tensor, int, int]]:
        """levels of (S, C, h, w) -> [(flat (S*h*w, C), h, w)] as used by :meth:`correlations`."""
        return [
            (fm.permute(0, 2, 3, 1).reshape(-1, fm.shape[1]), fm.shape[2], fm.shape[3])
            for fm in pyramid
        ]

    def correlations(
        self, pyramid: list[torch.Tensor], templates: torch.Tensor, coords: torch.Tensor, flats=None
    ) -> torch.Tensor:
        """pyramid: levels of (S, C, h, w); templates (S, N, 3, C); coords (S, N, 2) stride-8
        px -> (S, N, 3 * 196) ordered [template][level][window]. ``flats``: the pyramid from
        :meth:`channels_last`, computed once per clip."""
        s, n = coords.shape[:2]
        out = torch.empty(
            s,
            n,
            3,
            CORR_LEVELS,
            (2 * CORR_RADIUS + 1) ** 2,
            device=coords.device,
            dtype=coords.dtype,
        )
        if flats is None:
            flats = self.channels_last(pyramid)
        step = max(1, self.chunk_points)
        for j in range(0, n, step):
            sl = slice(j, j + step)
            for lvl, (flat, h, w) in enumerate(flats):
                out[:, sl, :, lvl] = _local_correlation_flat(
                    flat, h, w, templates[:, sl], coords[:, sl] / 2**lvl
                )
        return out.reshape(s, n, 3 * CORR_PER_TEMPLATE)

    # -- forward --------------------------------------------------------------------
    def forward(
        self,
        rgbs: torch.Tensor,
        queries: torch.Tensor,
        iters: int = 16,
        beautify: bool = False,
        delta_mult: float | None = None,
        feat_init: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Track ``queries`` from frame 0 through ``rgbs``.

        rgbs: (B, S, 3, H, W) float RGB 0..255; queries: (B, N, 2) px (x, y) in frame 0.
        Returns (B, S, N, 2) px; frame 0 is the query. ``beautify`` halves the updates of
        iterations ``itr > 3*iters//4``; ``delta_mult`` scales every update (the reference
        demo uses 0.5). ``feat_init`` (B, N, 128) replaces the frame-0 template (chaining).
        """
        b, s, _, h, w = rgbs.shape
        if s < 2:
            raise ValueError(f"Pips2.forward: need at least 2 frames, got S={s}")
        if min(h, w) < MIN_SIZE:
            raise ValueError(
                f"Pips2.forward: frames of {h}x{w} px are too small; the 4-level pyramid at "
                f"stride 8 needs height and width >= {MIN_SIZE} px"
            )
        par = next(self.parameters())
        dev, dt = par.device, par.dtype
        results = []
        for bi in range(b):
            fmaps = self.encode(rgbs[bi])  # S, C, h8, w8
            q = queries[bi].to(dev, dt) / self.stride  # N, 2
            feat0 = (
                feat_init[bi].to(dev, dt)
                if feat_init is not None
                else sample_features(fmaps[:1], q[None])[0]
            )
            results.append(self._refine(fmaps, q, feat0, iters, beautify, delta_mult) * self.stride)
        return torch.stack(results, dim=0)

    def _refine(self, fmaps, q, feat0, iters, beautify, delta_mult) -> torch.Tensor:
        """Iterative updates for one clip: fmaps (S, C, h, w), q (N, 2) stride-8 px -> (S, N, 2)."""
        s, c = fmaps.shape[:2]
        n = q.shape[0]
        pyramid = feature_pyramid(fmaps)
        flats = self.channels_last(pyramid)
        coords = q.unsqueeze(0).repeat(s, 1, 1)  # zero-velocity start, frame 0 locked
        t0 = feat0.unsqueeze(0).expand(s, n, c)  # S, N, C (fixed)
        t2 = t4 = t0
        ar = torch.arange(s, device=fmaps.device)
        inds2, inds4 = (ar - 2).clamp(min=0), (ar - 4).clamp(min=0)
        for itr in range(iters):
            coords = coords.detach()
            if itr >= 1:
                flat0, h0, w0 = flats[0]
                t2 = _sample_flat(flat0, h0, w0, inds2, coords[inds2])
                t4 = _sample_flat(flat0, h0, w0, inds4, coords[inds4])
            templ = torch.stack([t0, t2, t4], dim=2)  # S, N, 3, C
            fcorr = self.correlations(pyramid, templ, coords, flats=flats)  # S, N, 588
            flows = coords[1:] - coords[:-1]
            # S - 1 frame-to-frame flows; the last one fills the last slot (as the official
            # code since its fix of 2023-09-14, which its published model and results use)
            flows = torch.cat([flows, flows[-1:]], dim=0)
            fcorr_, flows_ = fcorr.permute(1, 0, 2), flows.permute(1, 0, 2)  # N, S, C
            step = max(1, self.chunk_points)  # points are independent in the update block
            delta = torch.cat(
                [
                    self.delta_block(fcorr_[j : j + step], flows_[j : j + step])
                    for j in range(0, n, step)
                ],
                dim=0,
            )  # N, S, 2
            del fcorr, fcorr_
            if delta_mult is not None:
                delta = delta * delta_mult
            if beautify and itr > 3 * iters // 4:
                delta = delta * 0.5
            coords = coords + delta.permute(1, 0, 2)
            coords[0] = q
        return coords
