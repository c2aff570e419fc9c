"""The core work behind the algorithms, free of QGIS: run in QGIS's own Python, or in a
separate interpreter (``TIMELAPSE_VELOCITY_PYTHON``) as ``python worker.py '<json>'``.

Why a separate interpreter: QGIS executables link the system GDAL and PROJ; PyPI wheels of
pyproj / pyogrio / laspy bundle their own, and loading both into one process crashes QGIS
(at exit or worse). A venv with the core, run as a child process, keeps them apart.

Subprocess protocol: the request ``{"task": name, "kwargs": {...}}`` comes on stdin (or as
argv[1]); stdout
carries JSON lines ``{"event": "progress", "percent": p, "text": t}``, ``{"event": "log",
"level": n, "message": m}``, then ``{"event": "result", "value": {...}}`` or ``{"event":
"error", "message": m, "known": bool}``. Exit code 0, 1 (known error) or 2 (crash).
"""

from __future__ import annotations

import json
import logging
import os
import sys

EXT_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "ext")
log = logging.getLogger("timelapse_velocity.qgis")


class CanceledError(Exception):
    """Raised from a progress update when the caller canceled; the stage stops, resumable."""


class StageProgress:
    """The pipeline's progress object for one bar (``update(n)``, ``close()``) mapped to an
    overall percentage: stage ``index`` of ``n_stages`` spans 100/n_stages percent.
    ``sink``: object with ``percent(p)``, ``text(t)`` and ``canceled() -> bool``."""

    def __init__(self, sink, index: int, n_stages: int, desc: str = "", total=None):
        self.sink, self.index, self.n = sink, index, max(n_stages, 1)
        self.total, self.done = total, 0
        if desc:
            sink.text(f"{desc}…")

    def update(self, n=1):
        self.done += n
        if self.sink.canceled():
            raise CanceledError("canceled")
        frac = min(self.done / self.total, 1.0) if self.total else 0.0
        self.sink.percent(100.0 * (self.index + frac) / self.n)

    def set_postfix_str(self, text: str):
        """A stage's status line (e.g. register: "iteration k of n, matches, RMSE") -> the
        feedback's progress text."""
        self.sink.text(str(text))

    def close(self):
        pass


def run_stages(sink, project_file: str, until: str, force: bool = False, project=None) -> dict:
    """Run the pipeline of ``project_file`` stage by stage up to ``until`` -> {output_dir,
    summary (stage states), summary_text, stages: [[name, ran, seconds]]}."""
    from timelapse_velocity.cli import format_summary
    from timelapse_velocity.config import load_project
    from timelapse_velocity.pipeline import STAGES, run, run_summary

    project = project or load_project(project_file)
    names = STAGES[: STAGES.index(until) + 1]
    ran = []
    for i, name in enumerate(names):
        if sink.canceled():
            raise CanceledError("canceled")
        sink.percent(100.0 * i / len(names))

        def factory(desc="", total=None, _i=i):
            return StageProgress(sink, _i, len(names), desc=desc, total=total)

        (res,) = run(project, stages=[name], until=until, force=force, progress=factory)
        log.info("%s: %s", res.name, f"ran ({res.seconds:.1f} s)" if res.ran else "up to date")
        ran.append([res.name, bool(res.ran), round(float(res.seconds), 3)])
    sink.percent(100.0)
    summary = run_summary(project)
    return {
        "output_dir": str(project.output_dir),
        "summary": summary,
        "summary_text": format_summary(summary),
        "stages": ran,
    }


def validate_survey(
    sink,
    project_file: str,
    rows: list,
    crs: str,
    source: str = "survey",
    timezone: str | None = None,
    time_format: str | None = None,
    force: bool = False,
) -> dict:
    """Survey rows (dicts point_id, time, E, N, H[, source] in ``crs``) -> survey CSV in the
    output folder -> run until validate -> validation.csv. Returns paths, counts, MAE (m)."""
    import pandas as pd

    from timelapse_velocity import survey_io
    from timelapse_velocity.config import load_project

    project = load_project(project_file)
    csv = survey_io.write_survey_csv(
        project.output_dir / survey_io.SURVEY_CSV_NAME,
        pd.DataFrame(rows),
        crs=crs,
        project_crs=project.project.crs,
        source=source,
        timezone=timezone or project.images.timezone,
        time_format=time_format,
    )
    log.info("%d survey rows written to %s", len(rows), csv)
    p2 = survey_io.project_with_survey(project, csv)
    run_stages(sink, project_file, "validate", force, project=p2)
    val = survey_io.write_validation(p2)
    pts = val[val["point_id"] != "MAE"] if len(val) else val
    mae = val.loc[val["point_id"] == "MAE", "diff_total_m"] if len(val) else []
    return {
        "validation_csv": str(project.output_dir / "validation.csv") if len(val) else "",
        "survey_csv": str(csv),
        "n_points": int(len(pts)),
        "mae_m": float(mae.iloc[0]) if len(mae) else None,
    }


def export_rasters(
    sink,
    project_file: str | None = None,
    velocities: str | None = None,
    crs: str = "EPSG:2056",
    resolution_m: float = 0.0,
    folder: str | None = None,
    force: bool = False,
) -> dict:
    """Monthly velocity rasters from a project (run until kinematics) or a velocities
    Parquet file (in ``crs``) -> {folder, rasters: [paths], n_months, resolution_m}."""
    from pathlib import Path

    import pandas as pd

    from timelapse_velocity.errors import InputError
    from timelapse_velocity.export.rasters import write_monthly_rasters

    if project_file:
        from timelapse_velocity.config import load_project

        project = load_project(project_file)
        run_stages(sink, project_file, "kinematics", force, project=project)
        vel = pd.read_parquet(project.work_dir / "velocities.parquet")
        crs, default_res = project.project.crs, project.export.raster_resolution_m
        default_folder = project.output_dir / "rasters"
    elif velocities:
        vel, default_res = pd.read_parquet(velocities), 2.0
        default_folder = Path(velocities).parent / "rasters"
    else:
        raise InputError("give a project.toml or a velocities Parquet file", key="PROJECT")
    folder = Path(folder) if folder else default_folder
    res = resolution_m or default_res
    sink.text("writing rasters…")
    paths = write_monthly_rasters(folder, vel, resolution_m=res, crs=crs)
    months = [p for p in paths if p.stem != "velocity_mean"]
    log.info("%d monthly rasters + mean in %s (%g m cells)", len(months), folder, res)
    return {
        "folder": str(folder),
        "rasters": [str(p) for p in paths],
        "n_months": len(months),
        "resolution_m": res,
    }


TASKS = {
    "run_stages": run_stages,
    "validate_survey": validate_survey,
    "export_rasters": export_rasters,
}


# ----------------------------------------------------------------------------- subprocess side


class _JsonSink:
    """Progress to stdout as JSON lines; cancel is the parent killing this process."""

    def percent(self, p):
        _emit(event="progress", percent=float(p))

    def text(self, t):
        _emit(event="progress", text=str(t))

    def canceled(self):
        return False


class _JsonLog(logging.Handler):
    def emit(self, record):
        _emit(event="log", level=record.levelno, message=record.getMessage())


def _emit(**obj):
    sys.stdout.write(json.dumps(obj, default=str) + "\n")
    sys.stdout.flush()


def main(argv=None) -> int:
    """Entry of the child process: run one task from the JSON request (argv[1] or stdin)."""
    import importlib.util
    import warnings

    argv = sys.argv[1:] if argv is None else argv
    if importlib.util.find_spec("timelapse_velocity") is None and os.path.isdir(EXT_DIR):
        sys.path.append(EXT_DIR)
    os.environ.setdefault("MPLBACKEND", "Agg")
    logger = logging.getLogger("timelapse_velocity")
    logger.addHandler(_JsonLog())
    logger.setLevel(logging.INFO)
    logging.captureWarnings(True)
    logging.getLogger("py.warnings").addHandler(_JsonLog())
    warnings.simplefilter("default")
    try:
        req = json.loads(argv[0] if argv else sys.stdin.read())
        from timelapse_velocity.errors import TimelapseVelocityError

        try:
            value = TASKS[req["task"]](_JsonSink(), **req.get("kwargs", {}))
        except TimelapseVelocityError as exc:
            _emit(event="error", message=str(exc), known=True)
            return 1
        _emit(event="result", value=value)
        return 0
    except Exception as exc:  # report, do not hang the parent
        import traceback

        _emit(
            event="error",
            message=f"{type(exc).__name__}: {exc}",
            known=False,
            traceback=traceback.format_exc(),
        )
        return 2


if __name__ == "__main__":
    sys.exit(main())
