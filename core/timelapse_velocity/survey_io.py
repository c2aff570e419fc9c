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
from .crs import transform_xyz
from .errors import InputError, require_columns
from .export.tables import write_validation_csv
from .io_utils import atomic_write_text
from .pipeline import NullProgress, run
from .survey_table import check_timezone, parse_times

#: columns of the normalised survey CSV
SURVEY_COLUMNS = ("point_id", "time", "E", "N", "H", "source")
#: default file name of the normalised survey table, inside the output folder
SURVEY_CSV_NAME = "survey_selected.csv"


def _iso_times(
    values: pd.Series, timezone: str, time_format: str | None, dayfirst: bool | None, path
) -> list:
    """Survey times (text, datetimes or Timestamps) -> ISO 8601 with offset, None if
    unreadable. Text goes through survey_table.parse_times (any mix of offsets; naive times
    local in ``timezone``, a skipped or repeated local hour is an InputError); naive
    datetimes are localised in ``timezone`` the same way."""
    values = values.reset_index(drop=True)
    is_text = values.map(lambda v: isinstance(v, str)).to_numpy()
    out: list = [None] * len(values)
    if is_text.any():
        text = values[is_text]
        t, _ = parse_times(
            text, timezone=timezone, time_format=time_format, dayfirst=dayfirst, path=path, line0=2
        )
        for i, ts in zip(np.flatnonzero(is_text), t):
            out[i] = None if pd.isna(ts) else ts.isoformat()
    for i in np.flatnonzero(~is_text):
        v = values.iloc[i]
        try:
            ts = pd.Timestamp(v)
        except (TypeError, ValueError):
            continue
        if pd.isna(ts):
            continue
        if ts.tzinfo is None:
            t, _ = parse_times(
                pd.Series([ts.isoformat()]), timezone=timezone, path=path, line0=int(i) + 2
            )
            ts = t.iloc[0]
        out[i] = ts.isoformat()
    return out


def write_survey_csv(
    path,
    rows: pd.DataFrame,
    *,
    crs: str,
    project_crs: str,
    source: str | None = None,
    timezone: str = "UTC",
    time_format: str | None = None,
    dayfirst: bool | None = None,
) -> Path:
    """Write survey rows as ``point_id,time,E,N,H,source`` (E, N, H in ``project_crs``, m;
    times ISO 8601 with offset).

    rows: DataFrame with ``point_id``, ``time`` (text, datetimes or Timestamps; naive ones
    are in ``timezone``, text parsed with ``time_format`` (strptime) when given, else by
    survey_table.parse_times: any mix of offsets and ``Z``), ``E``, ``N``, ``H`` (metres,
    in ``crs``) and optionally ``source`` (default ``source`` or 'survey'). InputError listing the
    rows with unparseable times or
    non-numeric coordinates. The file is rewritten only when its content changes, so the
    pipeline's fingerprints stay valid. Returns the path.
    """
    path = Path(path)
    need = SURVEY_COLUMNS[:5]  # source: optional
    require_columns(rows, need, "survey table", key="validation.columns", path=path)
    if rows.empty:
        raise InputError("the survey table has no rows", path=path, key="validation.path")
    xyz = rows[["E", "N", "H"]].apply(pd.to_numeric, errors="coerce").to_numpy(float)
    bad = np.flatnonzero(~np.isfinite(xyz).all(axis=1))
    if len(bad):
        raise InputError(
            f"survey rows {[int(i) + 1 for i in bad[:10]]} have no numeric E/N/H "
            "(check the height field or the layer's Z values)",
            path=path,
            key="validation.columns",
        )
    check_timezone(timezone, path=path)
    times = _iso_times(rows["time"], timezone, time_format, dayfirst, path)
    bad_t = [i for i, t in enumerate(times) if t is None]
    if bad_t:
        raise InputError(
            f"survey rows {[i + 1 for i in bad_t[:10]]} have no readable time "
            f"(e.g. {rows['time'].iloc[bad_t[0]]!r}; give the time format)",
            path=path,
            key="validation.time_format",
        )
    xyz = transform_xyz(xyz, crs, project_crs)
    src = (
        rows["source"].fillna(source or "survey").astype(str)
        if "source" in rows.columns
        else pd.Series([source or "survey"] * len(rows), index=rows.index)
    )
    out = pd.DataFrame(
        {
            "point_id": rows["point_id"].astype(str).str.strip().to_numpy(),
            "time": times,
            "E": xyz[:, 0],
            "N": xyz[:, 1],
            "H": xyz[:, 2],
            "source": src.to_numpy(),
        }
    )
    text = out.to_csv(index=False, float_format="%.4f", lineterminator="\n")
    if not (path.is_file() and path.read_text(encoding="utf-8") == text):
        atomic_write_text(path, text)
    return path


def project_with_survey(project: Project, survey_csv, *, keep_extra: bool = False) -> Project:
    """Copy of ``project`` whose ``[validation]`` reads ``survey_csv`` (written by
    :func:`write_survey_csv`: project CRS, times with offset); ``keep_extra`` keeps
    ``[[validation.extra]]``."""
    return replace(
        project,
        "validation",
        path=Path(survey_csv),
        crs=project.project.crs,
        columns={},
        source=None,
        time_format=None,
        dayfirst=False,
        timezone=None,
        extra=project.validation.extra if keep_extra else (),
    )


def write_validation(project: Project) -> pd.DataFrame:
    """The validate stage's table (work/validation.parquet) -> ``<output_dir>/validation.csv``
    (written when not empty); returns the table."""
    val = pd.read_parquet(project.work_dir / "validation.parquet")
    if not val.empty:
        write_validation_csv(project.output_dir / "validation.csv", val)
    return val


def validate_with_survey(
    project: Project, survey_csv, *, keep_extra: bool = False, force: bool = False, progress=None
) -> pd.DataFrame:
    """Run the pipeline until ``validate`` against ``survey_csv`` (from
    :func:`write_survey_csv`) and write
    ``<output_dir>/validation.csv`` -> the validation table (docs/ARCHITECTURE.md §5, + "MAE" row;
    empty when no survey point could be tracked).

    ``progress``: the pipeline's progress factory (default none).
    """
    p = project_with_survey(project, survey_csv, keep_extra=keep_extra)
    run(p, until="validate", force=force, progress=progress or NullProgress)
    return write_validation(p)


__all__ = [
    "SURVEY_COLUMNS",
    "SURVEY_CSV_NAME",
    "write_survey_csv",
    "project_with_survey",
    "write_validation",
    "validate_with_survey",
]
