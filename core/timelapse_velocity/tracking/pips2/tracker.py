"""Tracker protocol adapter for PIPs++ (``make_tracker("pips2", checkpoint=...)``).

PIPs++ has no visibility / confidence output: ``quality`` is 1.0 for every point and
frame and ``flags`` are 0; downstream quality control (forward-backward, LoD) must come
from elsewhere. Pixels are (x, y) = (column, row), origin at the centre of the top-left
pixel.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ...errors import InputError, TrackingError
from ..base import Frames, Motion, Progress, Queries, TrackResult
from .checkpoint import load_pips2

#: Setting of the original workflow (Hendrickx et al.): 19-frame batches, 45x45 grid,
#: full-resolution 2048x1536 frames.
PAPER = dict(S=19, N=2025, resolution="full")
#: Setting of the reference demo (aharley/pips2 demo.py): 48 frames at 512x896 (H, W).
DEMO = dict(S=48, resolution=(512, 896))


def _resolve_device(device: str):
    import torch

    if device in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


class Pips2Tracker:
    """PIPs++ on a batch of frames.

    checkpoint: path of the official ``model-*.pth``; device: "auto" | "cpu" | "cuda[:i]";
    iters: refinement iterations (16 as the reference); resolution: "full" or (H, W)
    working size (frames are resized bilinearly, coordinates scaled back);
    chunk_frames: frames per encoder call (None: automatic); clip_frames: longest clip
    given to the network at once, longer inputs are chained with a 1-frame overlap carrying
    the frame-0 template forward (None: all frames in one clip); beautify / delta_mult:
    update damping of the reference (see :meth:`Pips2.forward`).
    """

    #: enters the batch cache key (as ``KLTTracker.version``): bump it when a change of the
    #: network code or of this adapter changes the tracks, so cached batches are recomputed
    version = "1"

    def __init__(
        self,
        checkpoint,
        *,
        device: str = "auto",
        iters: int = 16,
        resolution="full",
        chunk_frames: int | None = None,
        clip_frames: int | None = None,
        beautify: bool = False,
        delta_mult: float | None = None,
    ):
        from .model import MIN_SIZE

        if resolution != "full":
            try:
                h, w = (int(v) for v in resolution)
            except (TypeError, ValueError):
                raise InputError(
                    f"expected 'full' or (height, width), got {resolution!r}",
                    key="tracking.pips2.resolution",
                ) from None
            if h < MIN_SIZE or w < MIN_SIZE:
                raise InputError(
                    f"working resolution {resolution!r} too small "
                    f"(height and width >= {MIN_SIZE} px)",
                    key="tracking.pips2.resolution",
                )
            resolution = (h, w)
        if clip_frames is not None and int(clip_frames) < 2:
            raise InputError(
                f"clip_frames must be >= 2, got {clip_frames!r}", key="tracking.pips2.clip_frames"
            )
        self.device = _resolve_device(device)
        self.iters = int(iters)
        self.resolution = resolution
        self.clip_frames = None if clip_frames is None else int(clip_frames)
        self.beautify = bool(beautify)
        self.delta_mult = delta_mult
        self.model = load_pips2(checkpoint, device=self.device, chunk_frames=chunk_frames)

    @classmethod
    def from_preset(cls, checkpoint, preset: dict, **options) -> Pips2Tracker:
        """Build with the resolution of ``PAPER`` or ``DEMO`` (S and N are the caller's)."""
        return cls(checkpoint, resolution=preset.get("resolution", "full"), **options)

    # ------------------------------------------------------------------------------
    def _to_tensor(self, frames: Sequence[np.ndarray]):
        """list of (H, W) gray or (H, W, 3) RGB uint8 -> (S, 3, h, w) 0..255 (uint8 at full
        resolution, float32 when resized), scale (sx, sy) = working / input size."""
        import torch
        import torch.nn.functional as F

        arrs = []
        shape = None
        for i, f in enumerate(frames):
            a = np.asarray(f)
            if a.ndim == 2:
                a = np.repeat(a[:, :, None], 3, axis=2)
            elif a.ndim == 3 and a.shape[2] == 1:
                a = np.repeat(a, 3, axis=2)
            elif not (a.ndim == 3 and a.shape[2] == 3):
                raise InputError(
                    f"frame {i}: expected (H, W) gray or (H, W, 3) RGB, got shape {a.shape}",
                    key="frames",
                )
            if shape is None:
                shape = a.shape[:2]
            elif a.shape[:2] != shape:
                raise InputError(
                    f"frame {i}: size {a.shape[:2]} differs from frame 0 {shape}", key="frames"
                )
            arrs.append(a)
        # uint8 until the encoder converts each chunk (2048x1536x19 float32 would be 0.7 GB)
        x = torch.from_numpy(
            np.ascontiguousarray(np.stack(arrs).astype(np.uint8, copy=False))
        ).permute(0, 3, 1, 2)
        h, w = shape
        if self.resolution == "full" or tuple(self.resolution) == (h, w):
            return x, (1.0, 1.0)
        th, tw = self.resolution
        x = torch.cat(
            [
                F.interpolate(x[i : i + 4].float(), (th, tw), mode="bilinear", align_corners=False)
                for i in range(0, len(x), 4)
            ]
        )
        return x, (tw / w, th / h)

    def track(
        self, frames: Frames, queries: Queries, *, progress: Progress = None, motion: Motion = None
    ):
        """frames: S images (gray or RGB uint8); queries (N, 2) px in frame 0 -> TrackResult
        with xy (S, N, 2) px of the input frames, quality 1.0, flags 0. ``motion`` (the
        camera's known motion) is not used: the network finds the points on its own."""
        import torch

        q = np.asarray(queries, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 2 or not np.isfinite(q).all():
            raise InputError(
                f"expected finite queries of shape (N, 2), got {q.shape}", key="queries"
            )
        s = len(frames)
        if s < 2:
            raise TrackingError(f"PIPs++ needs at least 2 frames, got {s}")
        n = len(q)
        if n == 0:
            return TrackResult(
                np.zeros((s, 0, 2)), np.zeros((s, 0), np.float32), np.zeros((s, 0), np.uint8)
            )
        rgbs, (sx, sy) = self._to_tensor(frames)
        # pixel centres: x_work + 0.5 = (x + 0.5) * sx
        qw = np.stack([(q[:, 0] + 0.5) * sx - 0.5, (q[:, 1] + 0.5) * sy - 0.5], axis=1)
        clip = self.clip_frames or s
        out = np.empty((s, n, 2), np.float64)
        out[0] = qw
        start, cur, feat0 = 0, torch.from_numpy(qw).float(), None
        with torch.no_grad():
            while start < s - 1:
                stop = min(s, start + clip)
                seq = rgbs[start:stop].unsqueeze(0)
                if feat0 is None and stop < s:  # chained: keep the frame-0 template
                    from .model import sample_features

                    fm0 = self.model.encode(rgbs[:1])
                    feat0 = sample_features(fm0, cur.to(fm0.device)[None] / self.model.stride)
                tr = self.model(
                    seq,
                    cur[None],
                    iters=self.iters,
                    beautify=self.beautify,
                    delta_mult=self.delta_mult,
                    feat_init=feat0,
                )[0]
                out[start + 1 : stop] = tr[1:].double().cpu().numpy()
                cur = tr[-1].float().cpu()
                if progress is not None:
                    progress(stop, s)
                start = stop - 1
        xy = np.stack([(out[..., 0] + 0.5) / sx - 0.5, (out[..., 1] + 0.5) / sy - 0.5], axis=-1)
        xy[0] = q
        return TrackResult(xy, np.ones((s, n), np.float32), np.zeros((s, n), np.uint8))
