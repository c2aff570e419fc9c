"""stabilize: homographies of every usable frame to the reference -> work/stabilize.parquet,
work/mask.png (usable area), work/stabilize_mask.png (usable area less the moving zones)."""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from ...errors import InputError
from ...frames import read_image
from ...io_utils import atomic_write_bytes, atomic_write_json, write_parquet
from ...stabilize import estimate_homographies
from ...zones import moving_pixels
from ..artifacts import IMAGE_PLANE_MARKER, load_frames, load_rendering, reference_index
from ..inputs import image_mask, load_zones
from ..stage import Stage
from ..state import file_signature

log = logging.getLogger(__name__)


def run(ctx):
    """Homographies of every usable frame to the reference, from the usable area without the
    moving zones (:func:`moving_zone_mask`). Incremental: rows of frames whose file,
    reference frame and mask are unchanged are reused from the previous run."""
    frames = load_frames(ctx)
    ref = reference_index(ctx, frames)
    ref_rgb = read_image(frames.at[ref, "path"])
    mask = image_mask(ctx, ref_rgb)
    image_plane_masks = image_plane_tracking(ctx)
    moving = None if image_plane_masks else moving_zone_mask(ctx, mask.shape)
    stab_mask = mask if moving is None else mask & ~moving
    if moving is not None and stab_mask.sum() < 0.1 * max(mask.sum(), 1):
        log.warning(
            "stabilize: the moving zones cover %.0f %% of the usable image; the "
            "homographies rest on the %.0f %% left",
            100 * (mask & moving).sum() / max(mask.sum(), 1),
            100 * stab_mask.sum() / max(mask.sum(), 1),
        )
    paths = frames["path"].tolist()
    sigs = [json.dumps(file_signature(Path(p))) for p in paths]
    key = _settings_key(sigs[ref], stab_mask)
    out = ctx.path("stabilize.parquet")
    cached = {} if ctx.force else _reusable_rows(out, key)
    todo = [i for i, sg in enumerate(sigs) if sg not in cached]
    bar = ctx.progress(desc="stabilize", total=len(todo) + 1 if todo else 0)
    rows = []
    if todo:
        local = [ref] + [i for i in todo if i != ref]

        def load_gray(j):
            bar.update(1)
            return read_image(paths[local[j]], gray=True)

        H = estimate_homographies(load_gray, len(local), 0, mask=stab_mask)
        for rec in H.to_dict("records"):
            i = local[int(rec["frame"])]
            if i in todo:
                rows.append({**rec, "frame": i})
    bar.close()
    for i, sg in enumerate(sigs):
        if sg in cached:
            rows.append({**cached[sg], "frame": i})
    H = pd.DataFrame(rows).sort_values("frame").reset_index(drop=True)
    H["path"] = [paths[i] for i in H["frame"]]
    H["signature"] = [sigs[i] for i in H["frame"]]
    H["settings_key"] = key
    write_parquet(H, out)
    written = []
    for name, m in (("mask.png", mask), ("stabilize_mask.png", stab_mask)):
        ok, buf = cv2.imencode(".png", m.astype(np.uint8) * 255)
        atomic_write_bytes(ctx.path(name), buf.tobytes())
        written.append(ctx.path(name))
    bad = H[~H["ok"].astype(bool)]
    summary = {
        "reference": frames.at[ref, "stem"],
        "n_ok": int(H["ok"].sum()),
        "n_failed": int(len(bad)),
        "n_computed": len(todo),
        "n_reused": len(sigs) - len(todo),
        "failed": [{"frame": int(f), "reason": r} for f, r in zip(bad["frame"], bad["reason"])],
        "median_rmse_px": float(np.nanmedian(H["rmse_px"])) if len(H) else None,
        "moving_masked_fraction": (
            float((mask & moving).sum() / max(mask.sum(), 1)) if moving is not None else 0.0
        ),
        "image_plane_masks": image_plane_masks,
    }
    marker = ctx.path(IMAGE_PLANE_MARKER)
    if image_plane_masks:
        summary["note"] = (
            "moving zones not masked (no geometry to place them in the image): "
            "fitted on the usable-area mask only"
            if ctx.project.image_plane
            else f"the image-plane masks of the earlier run are kept ({marker.name}) "
            "so that its tracks are reused; the moving zones are not masked"
        )
    return [out] + written + ([marker] if marker.exists() else []), summary


def _settings_key(ref_signature: str, stab_mask: np.ndarray) -> str:
    """Hash of what every row depends on besides its own frame: the reference frame's file
    signature and the (H, W) bool stabilisation mask."""
    mask_hash = hashlib.sha256(np.packbits(stab_mask).tobytes()).hexdigest()
    return hashlib.sha256((ref_signature + mask_hash).encode()).hexdigest()


def _reusable_rows(out: Path, key: str) -> dict:
    """``{file signature: row}`` of the previous stabilize.parquet when it was made with the
    settings ``key``, else empty."""
    if not out.exists():
        return {}
    prev = pd.read_parquet(out)
    if "settings_key" in prev and (prev["settings_key"] == key).all():
        return {sg: row for sg, row in zip(prev["signature"], prev.to_dict("records"))}
    return {}


def moving_zone_mask(ctx, shape: tuple[int, int]) -> np.ndarray | None:
    """(H, W) bool: reference-frame pixels on moving zones (:func:`zones.moving_pixels` of
    register's reference_render.npz); None without zones. Shape (H, W) must be the
    reference frame's."""
    zones = load_zones(ctx)
    if zones is None:
        return None
    rendering = load_rendering(ctx)
    if rendering.valid.shape != tuple(shape):
        raise InputError(
            f"reference rendering is {rendering.valid.shape[1]}x"
            f"{rendering.valid.shape[0]} px, the reference frame "
            f"{shape[1]}x{shape[0]}; expected the same (rerun register)",
            path=ctx.path("reference_render.npz"),
        )
    return moving_pixels(rendering.xyz, zones)


def image_plane_tracking(ctx) -> bool:
    """Whether stabilisation and the tracking grid use the image-plane masks (the usable-area
    mask only: no moving zones masked, no restriction to rendered pixels). True in
    image-plane mode (and then writes :data:`IMAGE_PLANE_MARKER`), and after it while the
    marker is there: adding a point cloud then keeps the homographies and grid, so every
    finished tracking batch is reused. ``--force`` (or deleting the marker) drops it: the
    stabilisation is then fitted outside the moving zones and everything is tracked again."""
    marker = ctx.path(IMAGE_PLANE_MARKER)
    if ctx.project.image_plane:
        if not marker.exists():
            atomic_write_json(
                marker,
                {
                    "written": pd.Timestamp.now(tz="UTC").isoformat(),
                    "note": "image-plane run: stabilisation on the usable-area mask only, grid "
                    "over it; kept when geometry is added so that the tracks are "
                    "reused. Delete this file (or run --force) to stabilise outside "
                    "the moving zones instead.",
                },
            )
        log.info(
            "stabilize: no geometry, the moving zones are not masked (usable-area mask "
            "only: banner, sky or images.mask)"
        )
        return True
    if marker.exists():
        if ctx.force:
            marker.unlink()
            return False
        log.info(
            "stabilize: keeping the image-plane masks of the earlier run so that its "
            "tracks are reused (delete %s or run --force to stabilise outside the moving "
            "zones)",
            marker,
        )
        return True
    return False


STAGE = Stage(
    "stabilize",
    run,
    sections=("images", "zones"),
    upstream=("frames", "register"),  # the moving zones are masked via the rendering
    inputs=lambda project: [project.images.mask],
)
