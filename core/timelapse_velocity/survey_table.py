"""Surveyors' tables as they are delivered: column names and times.

Shared by the survey reader (:func:`validation.read_survey`) and the velocity-only reference
series (:mod:`reference_series`).

Columns (:func:`find_column`): an explicit mapping wins; else the file column whose name,
compared without case, spaces, ``_``/``-``/``.`` and a trailing unit in brackets
(``"E [m]"``, ``"velocity (m/d)"``), equals one of :data:`SYNONYMS` of our name, in the
order listed there. ``X``/``Y`` are not synonyms: which of them is the easting depends on
the convention (Swiss LV03/LV95: ``Y`` = easting, ``X`` = northing), so the survey reader
decides from the CRS area of use (``validation._assign_xy``).

Times (:func:`parse_times`): each cell on its own, so one column may mix forms.
- A cell with an offset or ``Z`` (``2020-07-02T12:08:13.432+02:00``, ``...Z``, ``+0530``)
  is that instant; any mix of offsets is fine.
- A naive cell is local time in ``timezone`` (an IANA name; daylight saving time applied).
  A local time that does not exist (the hour skipped when DST starts) or occurs twice (the
  hour repeated when it ends) is an :class:`InputError` naming the file, column and rows:
  write the offset in the file, or give times in UTC and ``timezone = "UTC"``.
- Year-first cells (``2022-06-07``, ``2022/06/07 12:00``) are ISO order. Other numeric
  dates are day-first or month-first by ``dayfirst``; when it is None the column decides: a
  first field above 12 -> day-first, a second field above 12 -> month-first, else dotted
  dates (``07.06.2022``) are day-first (the German/Swiss convention) and slashed or dashed
  ones are refused as ambiguous (InputError asking for ``dayfirst``).
- ``time_format`` (strptime codes, ``%z`` allowed) replaces the guessing.
- A date column and a time-of-day column (``DATE`` + ``TIME GPS``) are joined
  (:func:`time_columns`).
Unreadable cells come back as NaT with a reason, so the caller can drop the rows and say so.
"""

from __future__ import annotations

import re
import warnings
import zoneinfo
from datetime import UTC, datetime

import numpy as np
import pandas as pd

from .errors import InputError

#: our column name -> accepted file column names, normalised by :func:`normalise_name`,
#: in order of preference.
SYNONYMS: dict[str, tuple[str, ...]] = {
    "point_id": (
        "pointid",
        "point",
        "id",
        "pid",
        "pointname",
        "name",
        "punkt",
        "punktnr",
        "punktnummer",
        "punktname",
        "pt",
        "station",
        "target",
        "prism",
        "nr",
    ),
    "time": (
        "time",
        "datetime",
        "timestamp",
        "datumzeit",
        "zeitpunkt",
        "zeit",
        "epoch",
        "date",
        "datum",
        "day",
    ),
    "E": ("e", "east", "easting", "rechtswert", "ecoord"),
    "N": ("n", "north", "northing", "hochwert", "ncoord"),
    "H": (
        "h",
        "z",
        "height",
        "elevation",
        "elev",
        "alt",
        "altitude",
        "hoehe",
        "höhe",
        "orthometricheight",
    ),
    "source": ("source", "quelle", "instrument", "method", "sensor"),
    "velocity": (
        "velocity",
        "vmperday",
        "velocitymperday",
        "velocitymd",
        "vmd",
        "v",
        "vel",
        "speed",
        "v3d",
        "v3dmperday",
        "geschwindigkeit",
    ),
    "t_start": (
        "tstart",
        "start",
        "from",
        "begin",
        "von",
        "datefrom",
        "timefrom",
        "startdate",
        "starttime",
    ),
    "t_end": ("tend", "end", "to", "until", "bis", "dateto", "timeto", "enddate", "endtime"),
    "zone": ("zone", "area", "gebiet", "sector"),
}
#: a date column's names and a time-of-day column's names: joined when both are present
DATE_NAMES = ("date", "datum", "day")
TIME_OF_DAY_NAMES = (
    "time",
    "timegps",
    "gpstime",
    "timeutc",
    "utctime",
    "zeit",
    "uhrzeit",
    "hour",
    "clock",
    "timeofday",
)
#: names for X / Y coordinates whose meaning (easting or northing) depends on the convention
XY_NAMES = {"x": ("x", "xcoord", "xlv95", "xlv03"), "y": ("y", "ycoord", "ylv95", "ylv03")}

_UNIT_SUFFIX = re.compile(r"[\[(][^\])]*[\])]\s*$")
_OFFSET = re.compile(
    r"\d:\d{2}(?::\d{2}(?:[.,]\d+)?)?\s*"
    r"(?:[Zz]|[+-]\d{2}(?::?\d{2})?|UTC|GMT)\s*$"
)
_YEAR_FIRST = re.compile(r"^\s*\d{4}[-/.]\d{1,2}[-/.]\d{1,2}(?:$|[T\s])")
_NUMERIC_DATE = re.compile(r"^\s*(\d{1,2})([./-])(\d{1,2})\2(\d{2,4})(?:$|[T\s])")
_TIME_OF_DAY = re.compile(r"^\s*\d{1,2}:\d{2}(?::\d{2}(?:[.,]\d+)?)?\s*$")


def normalise_name(name) -> str:
    """Column name -> comparable key: casefolded, a trailing ``[unit]``/``(unit)`` and every
    character other than letters and digits removed (``" Velocity (m/d) "`` -> ``velocity``)."""
    text = str(name).strip()
    base = _UNIT_SUFFIX.sub("", text).strip() or text
    return re.sub(r"[\W_]+", "", base.casefold())


def _mapped(df: pd.DataFrame, columns: dict, ours: str, path, key: str):
    want = columns[ours]
    names = [want] if isinstance(want, str) else list(want)
    missing = [c for c in names if c not in df.columns]
    if missing:
        raise InputError(
            f"column(s) {missing} (mapped to {ours!r}) not found; the file has {list(df.columns)}",
            path=path,
            key=f"{key}.{ours}",
        )
    return names


def find_column(
    df: pd.DataFrame,
    ours: str,
    *,
    columns: dict | None = None,
    path=None,
    key: str = "validation.columns",
    names=None,
) -> list[str] | None:
    """File column(s) for our name: ``columns[ours]`` (a name or a list), else the first of
    ``names`` (default ``SYNONYMS[ours]``, our own name first) that a column's normalised
    name equals -> [column] or None. InputError (``key.ours``) when a mapped column is
    missing."""
    columns = columns or {}
    if ours in columns:
        return _mapped(df, columns, ours, path, key)
    if ours in df.columns:
        return [ours]
    by_norm: dict[str, str] = {}
    for c in df.columns:
        by_norm.setdefault(normalise_name(c), c)
    for n in (normalise_name(ours), *(names if names is not None else SYNONYMS.get(ours, ()))):
        if n in by_norm:
            return [by_norm[n]]
    return None


def time_columns(
    df: pd.DataFrame,
    *,
    columns: dict | None = None,
    path=None,
    key: str = "validation.columns",
    ours: str = "time",
) -> list[str] | None:
    """Column(s) holding the time: the mapping; else a date column plus a time-of-day
    column (both named as in DATE_NAMES / TIME_OF_DAY_NAMES, the latter holding only
    ``hh:mm[:ss[.f]]``), joined with a space; else :func:`find_column`."""
    columns = columns or {}
    if ours in columns:
        return _mapped(df, columns, ours, path, key)
    if ours == "time":
        date = find_column(df, "date", names=DATE_NAMES)
        tod = find_column(df, "time_of_day", names=TIME_OF_DAY_NAMES)
        if date and tod and date != tod:
            vals = df[tod[0]].dropna().astype(str).str.strip()
            vals = vals[vals != ""]
            if len(vals) and vals.map(lambda v: bool(_TIME_OF_DAY.match(v))).all():
                return [date[0], tod[0]]
    return find_column(df, ours, columns=columns, path=path, key=key)


def joined_text(df: pd.DataFrame, cols: list[str]) -> pd.Series:
    """The cells of ``cols`` as text, joined with a space per row (missing cells -> '')."""
    parts = [df[c].astype(object).where(df[c].notna(), "").astype(str).str.strip() for c in cols]
    out = parts[0]
    for p in parts[1:]:
        out = out + " " + p
    return out.str.strip()


def check_timezone(tz: str, *, path=None, key: str = "validation.timezone") -> str:
    """InputError unless ``tz`` is an IANA zone name; returns it."""
    try:
        zoneinfo.ZoneInfo(str(tz))
    except (ValueError, KeyError, TypeError, zoneinfo.ZoneInfoNotFoundError):
        raise InputError(
            f'unknown time zone {tz!r}; expected an IANA name like "Europe/Zurich" or "UTC"',
            path=path,
            key=key,
        ) from None
    return str(tz)


def infer_dayfirst(
    text: pd.Series, *, path=None, column: str = "time", key: str = "validation.dayfirst"
) -> bool:
    """Day-first or month-first for the numeric non-ISO dates of a column (rule in the
    module docstring); False when there are none."""
    m = text.str.extract(_NUMERIC_DATE)
    m = m[m[0].notna()]
    if m.empty:
        return False
    a, b = m[0].astype(int), m[2].astype(int)
    if (a == b).all():  # 06/06/2022: the order does not matter
        return False
    if (a > 12).any():
        return True
    if (b > 12).any():
        return False
    if (m[1] == ".").all():
        return True
    example = text[text.str.match(_NUMERIC_DATE)].iloc[0]
    raise InputError(
        f"column {column!r}: dates like {example!r} can be day-first or "
        "month-first; set dayfirst = true (dd/mm/yyyy) or false (mm/dd/yyyy)",
        path=path,
        key=key,
    )


def _local_problem(naive: pd.Timestamp, tz: str) -> str:
    """'does not exist' / 'occurs twice' for a naive time that cannot be localised in tz."""
    z = zoneinfo.ZoneInfo(tz)
    d = naive.to_pydatetime()
    a, b = d.replace(tzinfo=z, fold=0), d.replace(tzinfo=z, fold=1)
    back = a.astimezone(UTC).astimezone(z).replace(tzinfo=None)
    if back != d:
        return "does not exist (clocks jump forward: start of daylight saving time)"
    if a.utcoffset() != b.utcoffset():
        return "occurs twice (clocks go back: end of daylight saving time)"
    return "cannot be placed in the time zone"


def _strptime_utc(text: pd.Series, fmt: str, tz: str) -> pd.Series:
    """Per-cell strptime -> UTC instants (naive results are local in tz; NaT if bad)."""
    out = []
    for v in text:
        try:
            d = datetime.strptime(v, fmt)
        except (TypeError, ValueError):
            out.append(pd.NaT)
            continue
        ts = pd.Timestamp(d)
        out.append(ts.tz_convert("UTC") if ts.tzinfo is not None else ts)
    return pd.Series(out, index=text.index, dtype=object)


def parse_times(
    raw: pd.Series,
    *,
    timezone: str,
    time_format: str | None = None,
    dayfirst: bool | None = None,
    path=None,
    column: str = "time",
    line0: int = 2,
    key: str = "validation",
) -> tuple[pd.Series, dict]:
    """Cells -> (times tz-aware in ``timezone``, {row index: reason} for unreadable cells).

    Rules in the module docstring. ``line0``: file line of the first row (for messages).
    InputError (naming ``path``, ``column`` and the file lines) for local times that do not
    exist or occur twice in ``timezone``, and for ambiguous day/month order.
    """
    check_timezone(timezone, path=path, key=f"{key}.timezone")
    text = pd.Series(raw, copy=False).astype(object).where(pd.Series(raw).notna(), "")
    text = text.astype(str).str.strip().reset_index(drop=True)
    utc = pd.Series(pd.NaT, index=text.index, dtype="datetime64[us, UTC]")
    naive = pd.Series(pd.NaT, index=text.index, dtype="datetime64[us]")
    if time_format:
        parsed = _strptime_utc(text, time_format, timezone)
        for i, v in parsed.items():
            if v is pd.NaT:
                continue
            if v.tzinfo is None:
                naive.iloc[i] = v
            else:
                utc.iloc[i] = v
    else:
        has_offset = text.str.contains(_OFFSET)
        year_first = text.str.match(_YEAR_FIRST)
        other = ~year_first & (text != "")
        df_flag = (
            dayfirst
            if dayfirst is not None
            else infer_dayfirst(text[other], path=path, column=column, key=f"{key}.dayfirst")
        )
        for sel_offset in (True, False):
            for sel_iso in (True, False):
                sel = (has_offset == sel_offset) & (year_first == sel_iso) & (text != "")
                if not sel.any():
                    continue
                kw = dict(format="ISO8601") if sel_iso else dict(format="mixed", dayfirst=df_flag)
                vals = (
                    text[sel].str.replace(r"\s+(UTC|GMT)$", "Z", regex=True)
                    if sel_offset
                    else text[sel]
                )
                try:
                    with np.errstate(all="ignore"):
                        t = pd.to_datetime(vals, errors="coerce", utc=sel_offset, **kw)
                    clean = sel_offset or (
                        pd.api.types.is_datetime64_dtype(t.dtype)
                        and not isinstance(t.dtype, pd.DatetimeTZDtype)
                    )
                except (ValueError, TypeError, OverflowError):
                    clean = False
                if clean and sel_offset:
                    utc[sel] = pd.to_datetime(t, utc=True).astype("datetime64[us, UTC]")
                elif clean:
                    naive[sel] = t.astype("datetime64[us]")
                else:  # offsets in forms the pattern missed: cell by cell
                    for i, v in vals.items():
                        ts = _one(v, sel_offset, kw)
                        if ts is pd.NaT or pd.isna(ts):
                            continue
                        if ts.tzinfo is not None:
                            utc.iloc[i] = ts.tz_convert("UTC")
                        else:
                            naive.iloc[i] = ts
    local = naive.dt.tz_localize(timezone, ambiguous="NaT", nonexistent="NaT")
    bad_local = naive.notna() & local.isna()
    if bad_local.any():
        idx = np.flatnonzero(bad_local.to_numpy())
        listed = "; ".join(
            f"row {i + line0} {text.iloc[i]!r} {_local_problem(naive.iloc[i], timezone)}"
            for i in idx[:10]
        )
        more = f" (and {len(idx) - 10} more)" if len(idx) > 10 else ""
        raise InputError(
            f"column {column!r}: local time in {timezone}: {listed}{more}; "
            "write the offset in the file (e.g. 2022-10-30T02:30+01:00) or give "
            'the times in UTC with timezone = "UTC"',
            path=path,
            key=f"{key}.timezone",
        )
    times = utc.where(utc.notna(), local.dt.tz_convert("UTC")).dt.tz_convert(timezone)
    reasons = {
        int(i): ("empty time" if text.iloc[i] == "" else f"unparseable time {text.iloc[i]!r}")
        for i in np.flatnonzero(times.isna().to_numpy())
    }
    return times, reasons


def _one(value: str, with_offset: bool, kw: dict):
    """One cell through pd.to_datetime (NaT when pandas cannot read it or it is outside
    the representable range)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ts = pd.Timestamp(pd.to_datetime(value, utc=with_offset, **kw))
        return ts.as_unit("us")
    except (ValueError, TypeError, OverflowError, pd.errors.OutOfBoundsDatetime):
        return pd.NaT


__all__ = [
    "SYNONYMS",
    "normalise_name",
    "find_column",
    "time_columns",
    "joined_text",
    "check_timezone",
    "infer_dayfirst",
    "parse_times",
]
