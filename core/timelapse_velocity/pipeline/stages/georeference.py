"""georeference: the pixel tracks back-projected onto the rendered ground ->
work/tracks3d.parquet (E, N, H in the project CRS, range and sigma in m)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ...georeference import backproject_tracks
from ...io_utils import write_parquet
from ..artifacts import load_camera, load_rendering
from ..stage import Stage


def run(ctx):
    if ctx.project.image_plane:
        return [], {"image_plane": True, "note": "image-plane mode: nothing to back-project"}
    tracks = pd.read_parquet(ctx.path("tracks.parquet"))
    camera, meta = load_camera(ctx)
    t3 = backproject_tracks(
        tracks,
        camera,
        load_rendering(ctx),
        max_reprojection_px=ctx.project.registration.max_reprojection_px,
        rmse_px=float(meta.get("rmse_px", 0.0)),
    )
    out = ctx.path("tracks3d.parquet")
    write_parquet(t3, out)
    summary = {
        "n_points": int(len(t3)),
        "n_valid": int(t3["valid"].sum()),
        "median_range_m": float(np.nanmedian(t3["range_m"])) if len(t3) else None,
        "median_sigma_m": float(np.nanmedian(t3["sigma_m"])) if len(t3) else None,
    }
    return [out], summary


STAGE = Stage("georeference", run, sections=("registration",), upstream=("register", "track"))
