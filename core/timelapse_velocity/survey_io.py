"""Validate a run against a survey table given at run time (QGIS layer, notebook frame).

The validate stage reads its survey points from ``[validation]`` in project.toml, and the
track stage tracks the visible survey points, so a survey chosen later must go through both.
:func:`write_survey_csv` normalises a table to ``point_id,time,E,N,H,source`` in the project
CRS; :func:`validate_with_survey` runs the pipeline until ``validate`` with a copy of the
project whose ``[validation]`` names that CSV (track, georeference, kinematics and validate
rerun the first time; an unchanged CSV is not rewritten, so a second run is up to date) and
writes ``<output_dir>/validation.csv``. project.toml itself is never modified: a later
``timelapse-velocity run project.toml`` with another ``[validation]`` reruns those stages.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .config import Project, replace
from .errors import InputError
from .io_utils import atomic_write_text

#: columns of the normalised survey CSV
SURVEY_COLUMNS = ("point_id", "time", "E", "N", "H", "source")
#: default file name of the normalised survey table, inside the output folder
SURVEY_CSV_NAME = "survey_selected.csv"


def _iso_time(value, timezone: str, time_format: str | None, dayfirst: bool):
    """One survey time (text, datetime or Timestamp) -> ISO 8601 with offset, or None.
    Naive times are in ``timezone``; text is parsed with ``time_format`` when given."""
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return None
    try:
        if isinstance(value, str):
            text = value.strip()
            if not text:
                return None
            if time_format:
                from datetime import datetime

                ts = pd.Timestamp(datetime.strptime(text, time_format))
            else:
                ts = pd.to_datetime(text, dayfirst=dayfirst)
        else:
            ts = pd.Timestamp(value)
    except (TypeError, ValueError):
        return None
    if ts is pd.NaT:
        return None
    if ts.tzinfo is None:
        ts = ts.tz_localize(timezone, ambiguous="NaT", nonexistent="NaT")
        if ts is pd.NaT:
            return None
    return ts.isoformat()


def write_survey_csv(path, rows: pd.DataFrame, *, crs: str, project_crs: str,
                     source: str | None = None, timezone: str = "UTC",
                     time_format: str | None = None, dayfirst: bool = False) -> Path:
    """Write survey rows as ``point_id,time,E,N,H,source`` (E, N, H in ``project_crs``, m;
    times ISO 8601 with offset).

    rows: DataFrame with ``point_id``, ``time`` (text, datetimes or Timestamps; naive ones
    are in ``timezone``, text parsed with ``time_format`` (strptime) when given, else
    pandas), ``E``, ``N``, ``H`` (metres, in ``crs``) and optionally ``source`` (default
    ``source`` or 'survey'). InputError listing the rows with unparseable times or
    non-numeric coordinates. The file is rewritten only when its content changes, so the
    pipeline's fingerprints stay valid. Returns the path.
    """
    from .crs import transform_xyz

    path = Path(path)
    missing = [c for c in ("point_id", "time", "E", "N", "H") if c not in rows.columns]
    if missing:
        raise InputError(f"survey table lacks column(s) {missing}; expected "
                         f"{list(SURVEY_COLUMNS)}", path=path, key="validation.columns")
    if rows.empty:
        raise InputError("the survey table has no rows", path=path, key="validation.path")
    xyz = rows[["E", "N", "H"]].apply(pd.to_numeric, errors="coerce").to_numpy(float)
    bad = np.flatnonzero(~np.isfinite(xyz).all(axis=1))
    if len(bad):
        raise InputError(f"survey rows {[int(i) + 1 for i in bad[:10]]} have no numeric E/N/H "
                         "(check the height field or the layer's Z values)", path=path,
                         key="validation.columns")
    try:
        import zoneinfo

        zoneinfo.ZoneInfo(timezone)
    except (ValueError, KeyError):
        raise InputError(f"unknown time zone {timezone!r}; expected an IANA name like "
                         "\"Europe/Zurich\" or \"UTC\"", path=path,
                         key="validation.timezone") from None
    times = [_iso_time(t, timezone, time_format, dayfirst) for t in rows["time"]]
    bad_t = [i for i, t in enumerate(times) if t is None]
    if bad_t:
        raise InputError(f"survey rows {[i + 1 for i in bad_t[:10]]} have no readable time "
                         f"(e.g. {rows['time'].iloc[bad_t[0]]!r}; give the time format)",
                         path=path, key="validation.time_format")
    xyz = transform_xyz(xyz, crs, project_crs)
    src = rows["source"].fillna(source or "survey").astype(str) if "source" in rows.columns \
        else pd.Series([source or "survey"] * len(rows), index=rows.index)
    out = pd.DataFrame({"point_id": rows["point_id"].astype(str).str.strip().to_numpy(),
                        "time": times,
                        "E": xyz[:, 0], "N": xyz[:, 1], "H": xyz[:, 2],
                        "source": src.to_numpy()})
    text = out.to_csv(index=False, float_format="%.4f", lineterminator="\n")
    if not (path.is_file() and path.read_text(encoding="utf-8") == text):
        atomic_write_text(path, text)
    return path


def project_with_survey(project: Project, survey_csv, *, keep_extra: bool = False) -> Project:
    """Copy of ``project`` whose ``[validation]`` reads ``survey_csv`` (written by
    :func:`write_survey_csv`: project CRS, times with offset); ``keep_extra`` keeps
    ``[[validation.extra]]``."""
    return replace(project, "validation", path=Path(survey_csv), crs=project.project.crs,
                   columns={}, source=None, time_format=None, dayfirst=False, timezone=None,
                   extra=project.validation.extra if keep_extra else ())


def write_validation(project: Project) -> pd.DataFrame:
    """The validate stage's table (work/validation.parquet) -> ``<output_dir>/validation.csv``
    (written when not empty); returns the table."""
    from .export.tables import write_validation_csv

    val = pd.read_parquet(project.work_dir / "validation.parquet")
    if not val.empty:
        write_validation_csv(project.output_dir / "validation.csv", val)
    return val


def validate_with_survey(project: Project, survey_csv, *, keep_extra: bool = False,
                         force: bool = False, progress=None) -> pd.DataFrame:
    """Run the pipeline until ``validate`` against ``survey_csv`` (from
    :func:`write_survey_csv`) and write
    ``<output_dir>/validation.csv`` -> the validation table (ARCHITECTURE §5, + "MAE" row;
    empty when no survey point could be tracked).

    ``progress``: the pipeline's progress factory (default none).
    """
    from .pipeline import NullProgress, run

    p = project_with_survey(project, survey_csv, keep_extra=keep_extra)
    run(p, until="validate", force=force, progress=progress or NullProgress)
    return write_validation(p)


__all__ = ["SURVEY_COLUMNS", "SURVEY_CSV_NAME", "write_survey_csv", "project_with_survey",
           "write_validation", "validate_with_survey"]
