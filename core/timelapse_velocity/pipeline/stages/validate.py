"""validate: image trajectories of the survey points against the survey ->
work/validation.parquet, survey.parquet; velocity-only reference series against the image
velocities -> work/reference_comparison.parquet."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ...io_utils import write_parquet
from ...reference_series import Selection, compare_reference, read_reference_series
from ...validation import survey_trajectories, validate
from ..inputs import load_survey
from ..stage import Stage


def run(ctx):
    if ctx.project.image_plane:
        return [], {
            "n_points": 0,
            "image_plane": True,
            "note": "image-plane mode: survey points cannot be placed in the image",
        }
    survey = load_survey(ctx)
    t3 = pd.read_parquet(ctx.path("tracks3d.parquet"))
    lod = pd.read_parquet(ctx.path("lod.parquet"))
    lod_all = lod.loc[lod["interval"] == "all", "lod_m_per_day"]
    out = ctx.path("validation.parquet")
    ref_out, ref_summary = _reference_comparison(ctx)
    if survey is None:
        write_parquet(pd.DataFrame(), out)
        return [out, ref_out], {"n_points": 0, **ref_summary}
    traj = survey_trajectories(t3)
    survey = survey.assign(point_id=survey["point_id"].astype(str))
    val = validate(
        survey,
        traj,
        lod_m_per_day=float(lod_all.iloc[0]) if len(lod_all) else 0.0,
        tolerance_days=ctx.project.validation.tolerance_days,
        match=ctx.project.validation.match,
    )
    write_parquet(val, out)
    write_parquet(survey, ctx.path("survey.parquet"))
    mae = val[val["point_id"] == "MAE"]
    summary = {
        "n_points": int((val["point_id"] != "MAE").sum()),
        "mae_diff_total_m": float(mae["diff_total_m"].iloc[0]) if len(mae) else None,
        "mae_direction_deg": float(mae["diff_direction_deg"].iloc[0]) if len(mae) else None,
        **ref_summary,
    }
    return [out, ctx.path("survey.parquet"), ref_out], summary


def _reference_comparison(ctx) -> tuple[Path, dict]:
    """Velocity-only reference series ([[validation.reference]]) vs the image velocities ->
    work/reference_comparison.parquet (empty without series) and summary numbers."""
    cfg = ctx.project.validation
    parts = []
    vel = pd.read_parquet(ctx.path("velocities.parquet")) if cfg.reference else None
    for i, ref in enumerate(cfg.reference):
        key = f"validation.reference[{i}]"
        series = read_reference_series(
            ref.path,
            columns=ref.columns or None,
            time_format=ref.time_format,
            dayfirst=ref.dayfirst,
            timezone=ref.timezone or ctx.project.images.timezone,
            units=ref.units,
            name=ref.name,
            key=key,
        )
        sel = (
            Selection(position=ref.position, radius_m=ref.radius_m)
            if ref.position
            else Selection(zone=ref.zone)
            if ref.zone
            else None
        )
        parts.append(
            compare_reference(
                series,
                vel,
                selection=sel,
                component=ref.component,
                tolerance_days=cfg.tolerance_days,
                path=ref.path,
                key=key,
            )
        )
    table = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()
    p = ctx.path("reference_comparison.parquet")
    write_parquet(table, p)
    if table.empty:
        return p, {}
    d = table["diff_m_per_day"].to_numpy(float)
    return p, {
        "n_reference_intervals": int(np.isfinite(d).sum()),
        "reference_mae_m_per_day": float(np.nanmean(np.abs(d))) if np.isfinite(d).any() else None,
    }


def input_files(project) -> list:
    """The survey files and the reference series files."""
    val = project.validation
    return [s.path for s in val.sources()] + [s.path for s in val.reference]


STAGE = Stage(
    "validate",
    run,
    sections=("validation",),
    upstream=("georeference", "kinematics"),
    inputs=input_files,
)
