"""export: the user-facing outputs in the output folder: velocities.gpkg (and PostGIS),
CSV tables, camera.json, monthly rasters, LAZ and text tracks, figures and the report;
the px/day tables, image rasters, figures and report in image-plane mode."""

from __future__ import annotations

import contextlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from ... import __version__
from ...execution import in_background
from ...export import figures, gpkg, laz, postgis, rasters, report, tables
from ...export.image_plane import pixel_velocity_map, write_pixel_rasters
from ...export.tables import write_text_tracks
from ...frames import read_image
from ...io_utils import write_parquet
from ...validation import velocity_series
from ...zones import read_zones
from ..artifacts import load_camera, load_frames, reference_index
from ..inputs import load_zones
from ..stage import Stage
from ..state import summaries

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class _Inputs:
    """What the export writes: the upstream stages' tables (tracks3d, velocities, lod,
    validation, the reference series comparison), the camera and its metadata, the zones
    (project CRS) and the dataset metadata of the GeoPackage."""

    t3: pd.DataFrame
    vel: pd.DataFrame
    lod: pd.DataFrame
    val: pd.DataFrame
    ref: pd.DataFrame
    camera: object
    cam_meta: dict
    zones: object
    metadata: dict


def run(ctx):
    if ctx.project.image_plane:
        return _export_image_plane(ctx)
    p = ctx.project
    inputs = _read_inputs(ctx)
    outputs: list[Path] = []
    # the figures (matplotlib; nothing else in this stage uses it) are drawn in a thread of
    # their own while the layers and tables are written
    drawing = (
        in_background(_figures, ctx, inputs, name="export-figures")
        if p.export.figures
        else contextlib.nullcontext()
    )
    with drawing as figures_job:
        pg_summary = _write_tables(ctx, inputs, outputs)
        figs = figures_job.result() if figures_job is not None else []
    outputs += figs
    if p.export.report:
        states = summaries(ctx, STAGE.upstream)  # every other stage; not a stale own state
        summary = report.report_summary(states, inputs.cam_meta, inputs.lod, inputs.val)
        summary["crs_operations"] = report.crs_operations(p)
        acc = pd.read_parquet(ctx.path("accuracy.parquet"))
        rp = report.write_report(
            ctx.out,
            summary=summary,
            figures=figs,
            tables={
                "Level of detection": inputs.lod,
                "Theoretical accuracy": acc,
                "Validation": inputs.val,
                **({"Reference series": inputs.ref} if len(inputs.ref) else {}),
            },
        )
        outputs.append(Path(rp))
    summary = {"n_outputs": len(outputs)}
    if pg_summary is not None:
        summary["postgis"] = pg_summary
    return outputs, summary


def _read_inputs(ctx) -> _Inputs:
    p, out = ctx.project, ctx.out
    camera, cam_meta = load_camera(ctx)
    kin_meta = json.loads(ctx.path("kinematics.json").read_text())
    zones = load_zones(ctx)
    if zones is None and (out / "zones_derived.gpkg").exists():
        zones = read_zones(out / "zones_derived.gpkg", project_crs=p.project.crs)
    metadata = {
        "software": f"timelapse-velocity {__version__}",
        "project": p.project.name,
        "crs": p.project.crs,
        "vertical_crs": p.project.vertical_crs,
        "lod_rule": p.kinematics.lod_rule,
        "tracker": p.tracking.method,
        "registration_rmse_px": cam_meta.get("rmse_px"),
        "matcher": cam_meta.get("matcher"),
        "camera_source": report.camera_source(cam_meta),
        "settings": kin_meta.get("settings"),
        "zones_derived": kin_meta.get("zones_derived", False),
    }
    return _Inputs(
        t3=pd.read_parquet(ctx.path("tracks3d.parquet")),
        vel=pd.read_parquet(ctx.path("velocities.parquet")),
        lod=pd.read_parquet(ctx.path("lod.parquet")),
        val=pd.read_parquet(ctx.path("validation.parquet")),
        ref=_read_reference_comparison(ctx),
        camera=camera,
        cam_meta=cam_meta,
        zones=zones,
        metadata=metadata,
    )


def _write_tables(ctx, inputs: _Inputs, outputs: list[Path]) -> dict | None:
    """The GeoPackage (and PostGIS), rasters, CSV tables, camera.json, LAZ and text tracks;
    their paths appended to ``outputs`` -> the PostGIS summary (None without PostGIS)."""
    p, out = ctx.project, ctx.out
    vel, t3, lod, val, ref = inputs.vel, inputs.t3, inputs.lod, inputs.val, inputs.ref
    crs, zones, metadata = p.project.crs, inputs.zones, inputs.metadata
    gp = out / "velocities.gpkg"
    gpkg.write_gpkg(gp, vel, t3, lod, val, crs=crs, metadata=metadata, zones=zones)
    outputs.append(gp)
    pg_summary = None
    if p.export.postgis:
        res = postgis.write_postgis(
            p.export.postgis,
            vel,
            t3,
            lod,
            val,
            crs=crs,
            metadata=metadata,
            zones=zones,
            schema=p.export.postgis_schema,
        )
        pg_summary = {
            "schema": res.schema,
            "srid": res.srid,
            "rows": res.rows,
            "styles": res.styles,
            "note": res.note,
        }
    if p.export.monthly_rasters:
        outputs += rasters.write_monthly_rasters(
            out / "rasters", vel, resolution_m=p.export.raster_resolution_m, crs=crs
        )
    vp = out / "validation.csv"
    tables.write_validation_csv(vp, val)
    outputs.append(vp)
    rcp = out / "reference_comparison.csv"
    if len(ref):
        tables.write_csv(rcp, ref)
        outputs.append(rcp)
    else:
        rcp.unlink(missing_ok=True)  # a series removed from project.toml
    zp = out / "zone_weekly_summary.csv"
    tables.write_csv(zp, tables.zone_weekly_summary(vel))
    outputs.append(zp)
    cp = out / "camera.json"
    camera = inputs.camera
    camera.save_json(cp, **{k: v for k, v in inputs.cam_meta.items() if k not in camera.to_dict()})
    outputs.append(cp)
    if p.export.laz:
        lp = out / "tracks3d.laz"
        laz.write_tracks_laz(lp, t3, vel, crs=crs)
        outputs.append(lp)
    if p.export.text_tracks:
        outputs += _write_text_tracks(ctx, t3)
    return pg_summary


def _read_reference_comparison(ctx) -> pd.DataFrame:
    """The validate stage's reference series comparison (empty when none)."""
    p = ctx.path("reference_comparison.parquet")
    return pd.read_parquet(p) if p.exists() else pd.DataFrame()


def _export_image_plane(ctx):
    """Export of an image-plane run: the px/day table (CSV, Parquet), monthly image-plane
    rasters, text tracks, figures and the report."""
    p, out = ctx.project, ctx.out
    pv = pd.read_parquet(ctx.path("pixel_velocities.parquet"))
    tracks = pd.read_parquet(ctx.path("tracks.parquet"))
    outputs = [tables.write_csv(out / "pixel_velocities.csv", pv)]
    write_parquet(pv, out / "pixel_velocities.parquet")
    outputs.append(out / "pixel_velocities.parquet")
    frames = load_frames(ctx)
    ref_img = read_image(frames.at[reference_index(ctx, frames), "path"])
    h, w = ref_img.shape[:2]
    if p.export.monthly_rasters:
        outputs += write_pixel_rasters(out / "rasters_image", pv, w, h)
    if p.export.text_tracks:
        outputs += _write_text_tracks(ctx, tracks)
    figs = []
    if p.export.figures:
        folder = out / "figures"
        for fn, path, kw in (
            (
                pixel_velocity_map,
                folder / "pixel_velocity_map.png",
                dict(image=ref_img, velocities=pv[pv["kind"] == "grid"]),
            ),
            (
                figures.track_quicklook,
                folder / "tracks_quicklook.png",
                dict(image=ref_img, tracks=tracks[tracks["kind"] == "grid"]),
            ),
        ):
            try:
                figs.append(fn(path, **kw))
            except Exception as exc:  # a figure must never lose the run's numbers
                log.warning("figure %s not written: %s", path.name, exc)
        outputs += figs
    states = summaries(ctx, STAGE.upstream)
    if p.export.report:
        fr, kin = states.get("frames", {}), states.get("kinematics", {})
        summary = {
            "project": p.project.name,
            "mode": "image plane (no point cloud): results in reference-frame pixels "
            "per day; add [pointcloud] for metres, the tracks are reused",
            "frames_usable": fr.get("n_usable"),
            "frames_skipped": fr.get("skipped", []),
            "median_grid_v_px_per_day": kin.get("median_grid_v_px_per_day"),
            "stages": states,
        }
        g = pv[pv["kind"] == "grid"]
        per_interval = (
            g.groupby(["t_start", "t_end"])["v_px_per_day"]
            .agg(["median", "count"])
            .reset_index()
            .rename(columns={"median": "median_v_px_per_day", "count": "n_intervals"})
        )
        outputs.append(
            Path(
                report.write_report(
                    out,
                    summary=summary,
                    figures=figs,
                    tables={"Image velocity per interval (grid, px/day)": per_interval},
                )
            )
        )
    return outputs, {"n_outputs": len(outputs), "image_plane": True}


def _write_text_tracks(ctx, tracks: pd.DataFrame) -> list[Path]:
    """The per-frame text files of the grid tracks in ``<output_dir>/tracks_txt/``."""
    stems = load_frames(ctx).set_index("frame")["stem"].to_dict()
    return write_text_tracks(ctx.out / "tracks_txt", tracks, stems)


def _figures(ctx, inputs: _Inputs) -> list[Path]:
    """The run's figures in ``<output_dir>/figures/`` (a figure that fails is logged and
    left out) and the registration's diagnostic figures -> their paths."""
    vel, lod, t3, ref = inputs.vel, inputs.lod, inputs.t3, inputs.ref
    folder = ctx.out / "figures"
    frames = load_frames(ctx)
    ref_img = read_image(frames.at[reference_index(ctx, frames), "path"])
    outs = []
    survey_series = None
    sp = ctx.path("survey.parquet")
    if sp.exists():
        survey_series = velocity_series(pd.read_parquet(sp))
    jobs = [
        (
            figures.velocity_map,
            folder / "velocity_map.png",
            dict(velocities=vel, zones=inputs.zones),
        ),
        (
            figures.velocity_timeseries,
            folder / "velocity_timeseries.png",
            dict(velocities=vel, survey_series=survey_series),
        ),
        (figures.stable_vs_moving, folder / "stable_vs_moving.png", dict(velocities=vel, lod=lod)),
        (
            figures.track_quicklook,
            folder / "tracks_quicklook.png",
            dict(image=ref_img, tracks=t3[t3["kind"] == "grid"]),
        ),
    ]
    if len(ref):
        jobs.append(
            (
                figures.reference_comparison,
                folder / "reference_comparison.png",
                dict(comparison=ref),
            )
        )
    else:
        (folder / "reference_comparison.png").unlink(missing_ok=True)
    for fn, path, kw in jobs:
        try:
            fn(path, **kw)
            outs.append(path)
        except Exception as exc:  # a figure must never lose the run's numbers
            log.warning("figure %s not written: %s", path.name, exc)
    diag = ctx.out / "figures" / "registration"
    if diag.is_dir():
        outs += sorted(diag.glob("*.png"))
    return outs


#: every other stage, in pipeline order (the order of the report's stage summaries)
STAGE = Stage(
    "export",
    run,
    sections=("export", "project"),
    upstream=("frames", "register", "stabilize", "track", "georeference", "kinematics", "validate"),
)
