"""kinematics: velocities (m/day), level of detection and accuracy per zone ->
work/velocities.parquet, lod.parquet, track_summary.parquet, accuracy.parquet,
kinematics.json; image velocities (px/day, pixel_velocities.parquet) in image-plane mode."""

from __future__ import annotations

import pandas as pd

from ...image_plane import pixel_velocities
from ...io_utils import atomic_write_json, write_parquet
from ...kinematics import compute_velocities
from ...zones import write_zones
from ..artifacts import load_camera
from ..inputs import load_zones
from ..stage import Stage


def run(ctx):
    if ctx.project.image_plane:
        return _pixel_kinematics(ctx)
    t3 = pd.read_parquet(ctx.path("tracks3d.parquet"))
    zones = load_zones(ctx)
    k = ctx.project.kinematics
    outputs = []
    camera, meta = load_camera(ctx)
    kin = compute_velocities(
        t3,
        zones,
        options=k.options(),
        zones_path=ctx.project.zones.path,
        focal_px=camera.focal_px,
        rmse_px=float(meta.get("rmse_px", 0.0)),
        max_reprojection_px=ctx.project.registration.max_reprojection_px,
    )
    derived = zones is None
    if kin.zones is not None and (derived or kin.settings.get("lod_zone_source") == "derived"):
        zp = ctx.out / "zones_derived.gpkg"
        write_zones(zp, kin.zones)
        outputs.append(zp)
    for name, df in (
        ("velocities", kin.velocities),
        ("lod", kin.lod),
        ("track_summary", kin.track_summary),
        ("accuracy", kin.accuracy if kin.accuracy is not None else pd.DataFrame()),
    ):
        p = ctx.path(f"{name}.parquet")
        write_parquet(df, p)
        outputs.append(p)
    atomic_write_json(
        ctx.path("kinematics.json"), {"settings": kin.settings, "zones_derived": derived}
    )
    outputs.append(ctx.path("kinematics.json"))
    v = kin.velocities
    med = v[(v["zone"] == "moving") & (v["kind"] == "grid") & ~v.get("outlier", False)]
    lod_all = kin.lod[(kin.lod["interval"] == "all")]
    summary = {
        "n_velocities": int(len(v)),
        "n_incoherent": int(kin.settings.get("n_incoherent", 0)),
        "median_moving_v3d_m_per_day": (float(med["v3d_m_per_day"].median()) if len(med) else None),
        "lod_m_per_day": float(lod_all["lod_m_per_day"].iloc[0]) if len(lod_all) else None,
        "lod_rule": k.lod_rule,
        "interval_frames": k.interval_frames,
        "zones_derived": derived,
        "fraction_above_lod_moving": float(med["above_lod"].mean()) if len(med) else None,
    }
    return outputs, summary


def _pixel_kinematics(ctx):
    """Kinematics without geometry: per-interval image velocities (px/day) of the tracks."""
    tracks = pd.read_parquet(ctx.path("tracks.parquet"))
    pv = pixel_velocities(tracks, interval_frames=ctx.project.kinematics.interval_frames)
    out = ctx.path("pixel_velocities.parquet")
    write_parquet(pv, out)
    g = pv[pv["kind"] == "grid"]
    summary = {
        "image_plane": True,
        "n_velocities": int(len(pv)),
        "median_grid_v_px_per_day": float(g["v_px_per_day"].median()) if len(g) else None,
        "p95_grid_v_px_per_day": (float(g["v_px_per_day"].quantile(0.95)) if len(g) else None),
    }
    return [out], summary


STAGE = Stage(
    "kinematics",
    run,
    sections=("zones", "kinematics"),
    upstream=("georeference",),
    inputs=lambda project: [project.zones.path],
)
