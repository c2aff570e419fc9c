"""The run report: ``report.html`` (self-contained, figures embedded as base64 PNG) and
``report.md`` (figures linked relative to the report folder) with the key numbers.

``summary`` is a plain dict; well-known keys are shown first with units (see
``KEY_LABELS``: registration RMSE, inliers, LoD per zone, median velocities, validation MAE,
skipped frames with reasons, CRS operations); any other key is listed after them. Values
may be scalars, dicts (shown as nested key/value lists), lists or DataFrames.
"""

from __future__ import annotations

import base64
import html
import os
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pandas as pd

from .. import __version__
from ..crs import describe_transforms
from ..io_utils import atomic_write_text, source_date_epoch
from .tables import format_times

#: summary key -> label shown in the report (in this order).
KEY_LABELS = {
    "project": "Project",
    "crs": "CRS",
    "period": "Period",
    "n_frames": "Frames used",
    "frames_usable": "Frames used",
    "camera_source": "Camera",
    "registration_rmse_px": "Registration RMSE (px)",
    "n_inliers": "Registration inliers",
    "registration_inliers": "Registration inliers",
    "matcher": "Matcher",
    "camera_quality": "Camera quality",
    "interval_frames": "Velocity interval (frames)",
    "lod_rule": "LoD rule",
    "lod_m_per_day": "LoD per zone (m/day)",
    "n_incoherent": "Velocities left out: unlike their neighbours'",
    "median_velocity_m_per_day": "Median velocity per zone (m/day)",
    "median_moving_v3d_m_per_day": "Median velocity, moving zone (m/day)",
    "validation_mae_m": "Validation MAE (m)",
    "validation_mae_m_per_day": "Validation MAE (m/day)",
    "skipped_frames": "Skipped frames (reason)",
    "frames_skipped": "Skipped frames (reason)",
    "crs_operations": "CRS operations used",
}


SKIPPED_KEYS = ("skipped_frames", "frames_skipped")


def _fmt(v) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, (float, np.floating)):
        return "n/a" if not np.isfinite(v) else f"{v:.4g}"
    if isinstance(v, (pd.Timestamp, datetime)):
        return pd.Timestamp(v).isoformat()
    return str(v)


def _label(key: str) -> str:
    return KEY_LABELS.get(key, key.replace("_", " "))


def _ordered_items(summary: dict):
    keys = [k for k in KEY_LABELS if k in summary] + [k for k in summary if k not in KEY_LABELS]
    return [(k, summary[k]) for k in keys]


def _skipped_rows(value):
    """Skipped frames given as DataFrame / list of dicts / dict -> list of 'frame: reason'."""
    if isinstance(value, pd.DataFrame):
        value = value.to_dict("records")
    if isinstance(value, dict):
        return [f"{k}: {v}" for k, v in value.items()]
    out = []
    for r in value or []:
        if isinstance(r, dict):
            name = r.get("path") or r.get("stem") or r.get("frame") or r.get("file")
            out.append(f"{name}: {r.get('reason', '')}")
        else:
            out.append(str(r))
    return out


# ---------------------------------------------------------------- markdown
def _md_table(df: pd.DataFrame) -> str:
    df = format_times(df)
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for row in df.itertuples(index=False):
        lines.append("| " + " | ".join(_fmt(x).replace("|", "\\|") for x in row) + " |")
    return "\n".join(lines)


def _md_value(key, value, depth: int = 0) -> str:
    if key in SKIPPED_KEYS:
        rows = _skipped_rows(value)
        return (f"{len(rows)}\n" + "\n".join(f"  - {r}" for r in rows)) if rows else "none"
    if isinstance(value, pd.DataFrame):
        return "\n\n" + _md_table(value) + "\n"
    if isinstance(value, dict):
        pad = "  " * (depth + 1)
        return "\n" + "\n".join(
            f"{pad}- {k}: {_md_value(k, v, depth + 1)}" for k, v in value.items()
        )
    if isinstance(value, (list, tuple)):
        return ("\n" + "\n".join(f"  - {_fmt(v)}" for v in value)) if value else "none"
    return _fmt(value)


def written_time() -> datetime:
    """When the report says it was written (UTC, whole seconds): ``SOURCE_DATE_EPOCH`` (unix
    s) when set, so that a rebuild on the same inputs writes identical bytes; else now."""
    return source_date_epoch() or datetime.now(UTC).replace(microsecond=0)


def _markdown(summary, figures, tables, folder: Path) -> str:
    out = [
        "# Time-lapse Velocity report",
        "",
        f"timelapse-velocity {__version__}, written {written_time().isoformat()}",
        "",
        "## Key numbers",
        "",
    ]
    for k, v in _ordered_items(summary):
        out.append(f"- **{_label(k)}**: {_md_value(k, v)}")
    if figures:
        out += ["", "## Figures", ""]
        for f in figures:
            rel = os.path.relpath(Path(f).resolve(), folder.resolve())
            out.append(f"![{Path(f).stem}]({Path(rel).as_posix()})")
            out.append("")
    for name, df in tables.items():
        out += ["", f"## {name}", "", _md_table(df)]
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------- html
def _html_value(key, value) -> str:
    e = html.escape
    if key in SKIPPED_KEYS:
        rows = _skipped_rows(value)
        if not rows:
            return "none"
        return f"{len(rows)}<ul>" + "".join(f"<li>{e(r)}</li>" for r in rows) + "</ul>"
    if isinstance(value, pd.DataFrame):
        return format_times(value).to_html(
            index=False, float_format=lambda x: f"{x:.4g}", border=0, classes="t"
        )
    if isinstance(value, dict):
        return (
            "<ul>"
            + "".join(f"<li>{e(str(k))}: {_html_value(k, v)}</li>" for k, v in value.items())
            + "</ul>"
        )
    if isinstance(value, (list, tuple)):
        return (
            "<ul>" + "".join(f"<li>{e(_fmt(v))}</li>" for v in value) + "</ul>" if value else "none"
        )
    return e(_fmt(value))


def _html(summary, figures, tables) -> str:
    e = html.escape
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        "<title>Time-lapse Velocity report</title><style>",
        "body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}",
        "table{border-collapse:collapse;font-size:90%}td,th{border:1px solid #ccc;"
        "padding:2px 6px;text-align:right}th{background:#eee}img{max-width:100%}",
        "</style></head><body>",
        "<h1>Time-lapse Velocity report</h1>",
        f"<p>timelapse-velocity {e(__version__)}, written {written_time().isoformat()}</p>",
        "<h2>Key numbers</h2><table class='key'>",
    ]
    for k, v in _ordered_items(summary):
        parts.append(
            f"<tr><th style='text-align:left'>{e(_label(k))}</th>"
            f"<td style='text-align:left'>{_html_value(k, v)}</td></tr>"
        )
    parts.append("</table>")
    if figures:
        parts.append("<h2>Figures</h2>")
        for f in figures:
            data = base64.b64encode(Path(f).read_bytes()).decode("ascii")
            parts.append(
                f"<figure><img alt='{e(Path(f).stem)}' "
                f"src='data:image/png;base64,{data}'><figcaption>{e(Path(f).stem)}"
                "</figcaption></figure>"
            )
    for name, df in tables.items():
        parts.append(f"<h2>{e(name)}</h2>")
        parts.append(
            format_times(df).to_html(
                index=False, border=0, na_rep="", float_format=lambda x: f"{x:.4g}"
            )
        )
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(
    folder,
    *,
    summary: dict,
    figures: list | None = None,
    tables: dict[str, pd.DataFrame] | None = None,
) -> Path:
    """Write ``report.html`` and ``report.md`` into ``folder``; returns the HTML path.

    ``figures``: PNG paths (embedded as base64 in the HTML, linked relative in the MD);
    missing files are listed as missing rather than failing the report.
    ``tables``: title -> DataFrame (times shown ISO 8601 with offset).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tables = dict(tables or {})
    figs, missing = [], []
    for f in figures or []:
        (figs if Path(f).is_file() else missing).append(Path(f))
    summary = dict(summary)
    if missing:
        summary["missing_figures"] = [str(m) for m in missing]
    atomic_write_text(folder / "report.md", _markdown(summary, figs, tables, folder))
    html_path = folder / "report.html"
    atomic_write_text(html_path, _html(summary, figs, tables))
    return html_path


def camera_source(cam_meta: dict) -> str:
    """How the reference camera came about (camera.json's keys), in words for the report
    and metadata."""
    if cam_meta.get("source") == "given":
        return f"given ({Path(cam_meta.get('camera_file', 'camera.json')).name}), not registered"
    return "registered"


def _match_depth_text(depth: dict) -> str:
    ranges = depth.get("match_range_m")
    if not ranges:
        return "n/a"
    share = depth.get("nearer_ground_share") or 0.0
    return " / ".join(f"{v:.0f}" for v in ranges) + f"; {share:.0%}"


def camera_quality_summary(cam_meta: dict) -> dict:
    """The report's camera-quality section from camera.json's keys: held-out reprojection
    error, coverage, parameter sigmas, iterations, convergence, warnings (none when
    camera.json predates these keys)."""
    if "heldout_px" not in cam_meta:
        return {}
    h = cam_meta.get("heldout_px") or {}
    sig = cam_meta.get("sigmas") or {}
    its = cam_meta.get("iterations") or []
    return {
        "held-out reprojection median / p95 (px)": (
            f"{_num(h.get('median'))} / {_num(h.get('p95'))}"
        ),
        "match coverage (share of 8x6 image cells)": _num(cam_meta.get("coverage")),
        "sigma rotation (deg), centre (m), focal (px), principal point (px)": ", ".join(
            _num(sig.get(k)) for k in ("rotation_deg", "centre_m", "focal_px", "principal_point_px")
        ),
        "free intrinsics besides the focal length (kept iteration)": next(
            (
                it.get("intrinsics", "n/a")
                for it in its
                if it.get("k") == cam_meta.get("best_iteration")
            ),
            "n/a",
        ),
        "matches' range p2 / p50 / p98 (m); visible ground nearer than half the nearest": (
            _match_depth_text(cam_meta.get("match_depth") or {})
        ),
        "iterations (kept)": f"{len(its)} ({cam_meta.get('best_iteration')})",
        "matches added by the fallback matcher": _per_iteration_text(its, "fallback_matches"),
        "near-ground matches (reduced images)": _per_iteration_text(its, "near_ground_matches"),
        "converged": bool(cam_meta.get("converged")),
        "warnings": list(cam_meta.get("warnings") or []) or "none",
        "residual map": cam_meta.get("residual_figure", "n/a"),
    }


def _per_iteration_text(iterations: list[dict], key: str) -> str:
    """'159 in iteration 4, 164 in 5' from the iterations' counts under ``key``; 'none'."""
    used = [(it.get("k"), n) for it in iterations if (n := it.get(key))]
    if not used:
        return "none"
    return ", ".join(
        f"{n} in iteration {k}" if i == 0 else f"{n} in {k}" for i, (k, n) in enumerate(used)
    )


def _num(v) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.3g}"


def report_summary(states: dict, cam_meta: dict, lod, val) -> dict:
    """The report's key numbers from the stage summaries (``{stage: summary}``) and
    camera.json's keys."""
    fr = states.get("frames", {})
    kin = states.get("kinematics", {})
    return {
        "camera_source": camera_source(cam_meta),
        "registration_rmse_px": cam_meta.get("rmse_px"),
        "registration_inliers": cam_meta.get("n_inliers"),
        "matcher": cam_meta.get("matcher"),
        "distortion_fitted": cam_meta.get("distortion_fitted"),
        "camera_quality": camera_quality_summary(cam_meta),
        "frames_usable": fr.get("n_usable"),
        "frames_skipped": fr.get("skipped", []),
        "median_moving_v3d_m_per_day": kin.get("median_moving_v3d_m_per_day"),
        "lod_m_per_day": kin.get("lod_m_per_day"),
        "interval_frames": kin.get("interval_frames"),
        "lod_rule": kin.get("lod_rule"),
        "n_incoherent": kin.get("n_incoherent"),
        "zones_derived": kin.get("zones_derived"),
        "validation_mae_m": states.get("validate", {}).get("mae_diff_total_m"),
        "stages": {k: v for k, v in states.items()},
    }


def crs_operations(project) -> list[dict]:
    """How each input CRS of the project was transformed into the project CRS (grid used,
    accuracy)."""
    srcs = [project.pointcloud.crs, project.camera.crs, project.registration.gcps_crs]
    srcs += [s.crs for s in project.validation.sources()]
    try:
        import laspy

        if project.pointcloud.path is not None:
            with laspy.open(str(project.pointcloud.path)) as f:
                c = f.header.parse_crs()
            if c is not None:
                srcs.append(c.to_string())
    except Exception:  # the header was read by the register stage already; best effort here
        pass
    return describe_transforms([s for s in srcs if s], project.project.crs)
