"""Results of earlier stages, read back from ``<output_dir>/work/``."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from ..camera import Camera
from ..errors import InputError
from ..render import Rendering

#: in work/: written by an image-plane run (no point cloud); while it is there, stabilize and
#: track keep the image-plane masks after a point cloud is added, so the tracks are reused
IMAGE_PLANE_MARKER = "image_plane.json"


def load_frames(ctx) -> pd.DataFrame:
    """Usable frames (ok and selected) of frames.parquet, ordered by ``frame``."""
    df = pd.read_parquet(ctx.path("frames.parquet"))
    return df[df["frame"] >= 0].sort_values("frame").reset_index(drop=True)


def reference_index(ctx, frames: pd.DataFrame) -> int:
    """Index (into the usable frames) of the reference frame: ``images.reference`` when
    given, else the first frame without a quality flag (fog, blur, dark, overexposed)."""
    ref = ctx.project.images.reference
    if ref is None:
        flags = [c for c in ("fog", "blurred", "dark", "overexposed") if c in frames]
        clean = ~frames[flags].any(axis=1) if flags else pd.Series(True, index=frames.index)
        return int(clean.idxmax()) if clean.any() else 0
    hit = frames.index[frames["stem"] == Path(ref).stem]
    if len(hit) == 0:
        raise InputError(
            f"reference frame {ref!r} is not among the usable frames",
            path=ctx.project.path,
            key="images.reference",
        )
    return int(hit[0])


def load_camera(ctx) -> tuple[Camera, dict]:
    """The reference camera of register (work/camera.json) and all the file's keys."""
    p = ctx.path("camera.json")
    return Camera.load_json(p), json.loads(p.read_text())


def load_rendering(ctx):
    """The point cloud rendered from the reference camera (work/reference_render.npz),
    cached in ``ctx.cache``."""
    if "rendering" not in ctx.cache:
        ctx.cache["rendering"] = Rendering.load_npz(ctx.path("reference_render.npz"))
    return ctx.cache["rendering"]
