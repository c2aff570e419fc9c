"""Image discovery, timestamps, schedule selection and per-frame quality flags.

Scanning never decodes images: file names are listed with ``os.scandir`` and times parsed
from the names (or from the EXIF header only). Naive times are local times in
``images.timezone``; the result carries timezone-aware timestamps.
"""

from __future__ import annotations

import datetime as dt
import fnmatch
import logging
import os
import re
import zoneinfo
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from PIL import Image

from .errors import InputError

#: where a frame's time comes from (``[images] timestamp``)
TIMESTAMP_SOURCES = ("filename", "exif")

log = logging.getLogger(__name__)

FRAME_COLUMNS = [
    "frame",
    "path",
    "stem",
    "time",
    "selected",
    "ok",
    "reason",
    "width",
    "height",
    "brightness",
    "contrast",
    "sharpness",
    "overexposed",
    "dark",
    "fog",
    "blurred",
]


def list_images(folder: Path, pattern: str) -> list[Path]:
    """Files in ``folder`` matching the glob ``pattern`` (case-insensitive), sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("image folder not found", path=folder, key="images.dir")
    rx = re.compile(fnmatch.translate(pattern), re.IGNORECASE)
    with os.scandir(folder) as it:
        names = sorted(e.name for e in it if e.is_file() and rx.match(e.name))
    return [folder / n for n in names]


def parse_filename_time(stem: str, fmt: str) -> dt.datetime:
    """Naive datetime from a file stem with a strptime format.

    Extra trailing digits are allowed and read as a decimal fraction of a second
    (``m220606170502705`` with ``m%y%m%d%H%M%S`` -> 17:05:02.705). Raises ValueError.
    """
    try:
        return dt.datetime.strptime(stem, fmt)
    except ValueError as exc:
        msg = str(exc)
        if not msg.startswith("unconverted data remains: "):
            raise
        rest = msg.split(": ", 1)[1]
        if not rest.isdigit():
            raise
        head = stem[: len(stem) - len(rest)]
        base = dt.datetime.strptime(head, fmt)
        frac = int(rest) / (10 ** len(rest))
        return base + dt.timedelta(microseconds=round(frac * 1e6))


def exif_time(path: Path) -> dt.datetime:
    """DateTimeOriginal (or DateTime) of an image's EXIF header, naive. Raises ValueError."""
    with Image.open(path) as im:
        exif = im.getexif()
        value = exif.get_ifd(0x8769).get(36867) or exif.get(306)
        sub = exif.get_ifd(0x8769).get(37521)
    if not value:
        raise ValueError("no EXIF DateTimeOriginal/DateTime tag")
    t = dt.datetime.strptime(str(value).strip(), "%Y:%m:%d %H:%M:%S")
    if sub and str(sub).strip().isdigit():
        s = str(sub).strip()
        t += dt.timedelta(microseconds=round(int(s) / 10 ** len(s) * 1e6))
    return t


def localize(naive: dt.datetime, tz: zoneinfo.ZoneInfo) -> tuple[pd.Timestamp, str]:
    """Attach a time zone; returns (aware timestamp, note) — note flags DST ambiguity/gaps."""
    aware = naive.replace(tzinfo=tz)
    note = ""
    # round trip through UTC detects non-existent local times (spring-forward gap)
    back = aware.astimezone(dt.UTC).astimezone(tz).replace(tzinfo=None)
    if back != naive:
        note = "non-existent local time (DST gap), shifted"
        aware = aware.astimezone(dt.UTC).astimezone(tz)
    elif naive.replace(tzinfo=tz, fold=1).utcoffset() != aware.utcoffset():
        note = "ambiguous local time (DST end), first occurrence used"
    return pd.Timestamp(aware), note


def scan_times(
    paths: list[Path],
    *,
    timestamp: str,
    fmt: str,
    timezone: str,
    source_key: str = "images.filename_time_format",
) -> pd.DataFrame:
    """Parse the time of every file -> DataFrame[path, stem, time, reason].

    Unparseable names raise InputError when *no* file parses (the format is wrong), else the
    bad files are kept with ``time`` NaT and a ``reason`` (skipped, reported).
    """
    tz = zoneinfo.ZoneInfo(timezone)
    strs = [os.fspath(p) for p in paths]
    stems = [os.path.splitext(os.path.basename(x))[0] for x in strs]
    fast = _scan_filename_fast(stems, fmt, timezone) if timestamp != "exif" else None
    times = (
        fast
        if fast is not None
        else pd.Series(pd.NaT, index=range(len(strs)), dtype=f"datetime64[us, {timezone}]")
    )
    reasons = [""] * len(strs)
    first_error = None
    todo = range(len(strs)) if fast is None else np.flatnonzero(fast.isna().to_numpy())
    for k in todo:
        p = Path(strs[k])
        try:
            naive = exif_time(p) if timestamp == "exif" else parse_filename_time(stems[k], fmt)
            t, reasons[k] = localize(naive, tz)
            times.iloc[k] = t
        except (ValueError, OSError) as exc:
            first_error = first_error or (p, exc)
            reasons[k] = f"timestamp not parsed: {exc}"
    df = pd.DataFrame({"path": strs, "stem": stems, "time": times.to_numpy(), "reason": reasons})
    if len(df) and df["time"].isna().all():
        p, exc = first_error
        what = (
            "EXIF time"
            if timestamp == "exif"
            else f"time from file name {p.stem!r} with format {fmt!r}"
        )
        raise InputError(
            f"cannot read the {what}: {exc}. Expected names like "
            f"{dt.datetime(2022, 6, 6, 17, 5, 2).strftime(fmt)}",
            path=p,
            key="images.timestamp" if timestamp == "exif" else source_key,
        )
    df["time"] = pd.to_datetime(df["time"], utc=True).dt.tz_convert(timezone)
    return df


#: strptime directives of fixed width (when zero padded) that the fast scan path handles
_FIXED_WIDTH = re.compile(r"%[YymdHMS%]")


def _scan_filename_fast(stems: list[str], fmt: str, timezone: str) -> pd.Series | None:
    """Vectorised file-name times for fixed-width formats -> Series of aware times (UTC
    instants in ``timezone``), NaT where the slow path must decide (unpadded or unparseable
    names, DST gaps/ambiguity). None when the format is not fixed-width.

    Same result as ``localize(parse_filename_time(stem, fmt))`` for the rows it answers: the
    name's head of the formatted width is parsed with the format, trailing digits are a
    decimal fraction of a second.
    """
    if "%" in _FIXED_WIDTH.sub("", fmt) or not stems:
        return None
    width = len(dt.datetime(2000, 1, 1).strftime(fmt))
    st = pd.Series(stems, dtype=object)
    lens = st.str.len().to_numpy()
    heads = st.str.slice(0, width)
    rests = st.str.slice(width)
    digits = rests.str.fullmatch(r"\d*").to_numpy(bool)
    naive = pd.to_datetime(heads.where((lens >= width) & digits), format=fmt, errors="coerce")
    naive = pd.DatetimeIndex(naive).as_unit("us")
    has = np.flatnonzero((lens > width) & digits)
    if len(has):
        frac_us = np.zeros(len(st), np.int64)
        frac_us[has] = [round(int(x) / 10 ** len(x) * 1e6) for x in rests.iloc[has]]
        naive = naive + pd.to_timedelta(frac_us, unit="us")
    aware = naive.tz_localize(timezone, ambiguous="NaT", nonexistent="NaT")
    return pd.Series(aware, dtype=f"datetime64[us, {timezone}]")


def select_schedule(
    times: pd.Series,
    *,
    every: dt.timedelta | None,
    time_of_day: dt.time | None,
    start=None,
    end=None,
) -> np.ndarray:
    """Boolean selection over ``times`` (tz-aware): within [start, end], then one frame per
    ``every`` period, the one closest to ``time_of_day`` (or the first in the period)."""
    t = pd.to_datetime(times)
    sel = t.notna().to_numpy().copy()
    tz = t.dt.tz
    if start is not None:
        s = pd.Timestamp(start)
        s = s.tz_localize(tz) if s.tzinfo is None else s
        sel &= (t >= s).to_numpy()
    if end is not None:
        e = pd.Timestamp(end)
        e = e.tz_localize(tz) if e.tzinfo is None else e
        sel &= (t <= e).to_numpy()
    if time_of_day is not None and every is None:
        every = dt.timedelta(days=1)
    if every is None or not sel.any():
        return sel
    idx = np.flatnonzero(sel)
    tt = t.iloc[idx]
    origin = tt.min().normalize()
    period = pd.Timedelta(every)
    bins = ((tt - origin) // period).to_numpy()
    if time_of_day is not None:
        tod = (tt - tt.dt.normalize()).dt.total_seconds().to_numpy()
        target = time_of_day.hour * 3600 + time_of_day.minute * 60 + time_of_day.second
        score = np.abs(tod - target)
    else:
        score = (tt - origin).dt.total_seconds().to_numpy()
    order = np.lexsort((score, bins))
    keep = np.zeros(len(idx), bool)
    _, first = np.unique(bins[order], return_index=True)
    keep[order[first]] = True
    out = np.zeros(len(t), bool)
    out[idx[keep]] = True
    return out


def frame_quality(gray: np.ndarray) -> dict:
    """Quality statistics of a (H, W) uint8 frame (0..255 units): brightness (mean), contrast
    (std of the high-pass image), sharpness (std of the Laplacian), over/under-exposed fractions."""
    g = gray
    if max(g.shape) > 1024:  # statistics do not need full resolution
        s = 1024 / max(g.shape)
        g = cv2.resize(g, (int(g.shape[1] * s), int(g.shape[0] * s)), interpolation=cv2.INTER_AREA)
    g = g.astype(np.float32)
    lap = cv2.Laplacian(g, cv2.CV_32F)
    # local contrast: std of the image minus a ~1/40-width blur (insensitive to vignetting
    # and sky gradients, which inflate the global std of foggy frames)
    k = max(3, (max(g.shape) // 40) | 1)
    local = g - cv2.GaussianBlur(g, (k, k), 0)
    return {
        "brightness": float(g.mean()),
        "contrast": float(local.std()),
        "sharpness": float(lap.var() ** 0.5),
        "overexposed": float((g >= 250).mean()),
        "dark": float((g <= 5).mean()),
    }


def read_image(path, *, gray: bool = False) -> np.ndarray:
    """Decode an image file -> (H, W, 3) uint8 RGB or (H, W) uint8. Raises InputError."""
    data = np.fromfile(str(path), dtype=np.uint8)
    if data.size == 0:
        raise InputError("empty file (0 bytes)", path=path)
    if not _jpeg_complete(path, data):
        raise InputError("truncated JPEG (no end-of-image marker)", path=path)
    img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR)
    if img is None:
        raise InputError("not a readable image", path=path)
    return img if gray else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _jpeg_complete(path, data: np.ndarray) -> bool:
    if str(path).lower().endswith((".jpg", ".jpeg")) and data[:2].tobytes() == b"\xff\xd8":
        tail = data[-64:].tobytes()
        return b"\xff\xd9" in tail
    return True


def discover_frames(images, *, progress=None) -> pd.DataFrame:
    """Scan, time-stamp, select and quality-check the frames of a project.

    ``images``: :class:`~timelapse_velocity.config.ImagesSection`. Returns a DataFrame with
    FRAME_COLUMNS: ``frame`` is the index among usable selected frames (-1 otherwise),
    ``ok`` False with a ``reason`` for skipped frames (never silently dropped).
    Raises InputError when no usable frame remains.
    """
    paths = list_images(images.dir, images.pattern)
    if not paths:
        raise InputError(
            f"no images match {images.pattern!r}", path=images.dir, key="images.pattern"
        )
    df = scan_times(
        paths, timestamp=images.timestamp, fmt=images.filename_time_format, timezone=images.timezone
    )
    df["selected"] = select_schedule(
        df["time"],
        every=images.every,
        time_of_day=images.time_of_day,
        start=images.start,
        end=images.end,
    )
    df["ok"] = df["time"].notna()
    dup = df["time"].duplicated(keep="first") & df["time"].notna()
    df.loc[dup, "ok"] = False
    df.loc[dup, "reason"] = "duplicate timestamp (an earlier file has the same time)"
    df = df.sort_values(["time", "stem"], na_position="last", kind="stable").reset_index(drop=True)
    for col in ("width", "height"):
        df[col] = -1
    for col in ("brightness", "contrast", "sharpness", "overexposed", "dark"):
        df[col] = np.nan
    ref_size = None
    todo = np.flatnonzero(df["selected"].to_numpy() & df["ok"].to_numpy())
    for n, i in enumerate(todo):
        path = df.at[i, "path"]
        try:
            gray = read_image(path, gray=True)
        except InputError as exc:
            df.at[i, "ok"] = False
            df.at[i, "reason"] = str(exc).split(": ", 1)[-1]
            log.warning("skipping frame %s: %s", path, df.at[i, "reason"])
            continue
        h, w = gray.shape
        df.at[i, "width"], df.at[i, "height"] = w, h
        if ref_size is None:
            ref_size = (w, h)
        elif (w, h) != ref_size:
            df.at[i, "ok"] = False
            df.at[i, "reason"] = (
                f"image size {w}x{h} differs from the series ({ref_size[0]}x{ref_size[1]})"
            )
            log.warning("skipping frame %s: %s", path, df.at[i, "reason"])
            continue
        for k, v in frame_quality(gray).items():
            df.at[i, k] = v
        if progress:
            progress(n + 1, len(todo))
    _flag_quality(df)
    usable = df["selected"] & df["ok"]
    if not usable.any():
        why = (
            df.loc[df["selected"], "reason"].iloc[0]
            if df["selected"].any()
            else "none selected by start/end/every"
        )
        raise InputError(
            f"no usable frame: every selected image was skipped ({why})",
            path=images.dir,
            key="images",
        )
    df["frame"] = -1
    df.loc[usable, "frame"] = np.arange(int(usable.sum()))
    df["reason"] = df["reason"].fillna("")
    return df[FRAME_COLUMNS]


def _flag_quality(df: pd.DataFrame) -> None:
    """Flags relative to the series: fog/low contrast, blur, over/under-exposure."""
    ok = df["ok"] & df["contrast"].notna()
    med_c = df.loc[ok, "contrast"].median() if ok.any() else np.nan
    med_s = df.loc[ok, "sharpness"].median() if ok.any() else np.nan
    df["fog"] = ok & (df["contrast"] < 0.5 * med_c)
    df["blurred"] = ok & (df["sharpness"] < 0.4 * med_s) & ~df["fog"]
    df["overexposed"] = df["overexposed"].fillna(0) > 0.5
    df["dark"] = df["dark"].fillna(0) > 0.5
