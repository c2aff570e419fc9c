"""Atomic file writes and small I/O helpers shared by every stage.

Every artifact is written to a temporary file in the target folder, flushed, fsynced and
renamed over the target, so a killed run never leaves a half-written file behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np


@contextlib.contextmanager
def atomic_path(path, suffix: str | None = None):
    """Yield a temporary path next to ``path``; rename it over ``path`` on success.

    Use for writers that want a file name (GDAL, laspy, pyarrow). The temporary file keeps
    the target's suffix so drivers pick the right format.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=suffix or path.suffix, dir=path.parent
    )
    os.close(fd)
    os.unlink(tmp)  # let the writer create it (some drivers refuse an existing file)
    try:
        yield Path(tmp)
        if os.path.exists(tmp):
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())


def atomic_write_text(path, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def json_default(o):
    """``json.dumps`` default: numpy arrays -> lists, numpy scalars -> Python numbers."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def atomic_write_json(path, obj) -> None:
    """Write ``obj`` as indented JSON atomically (numpy scalars/arrays allowed)."""
    atomic_write_text(path, json.dumps(obj, indent=2, default=json_default, sort_keys=False))


def write_parquet(df, path) -> None:
    """Write a pandas DataFrame to Parquet atomically (deterministic: no pandas index)."""
    with atomic_path(path) as tmp:
        df.to_parquet(tmp, index=False)


def source_date_epoch():
    """``SOURCE_DATE_EPOCH`` (unix seconds, the reproducible-builds convention) as a UTC
    datetime, or None when it is not set to a whole number."""
    from datetime import UTC, datetime

    sde = os.environ.get("SOURCE_DATE_EPOCH", "").strip()
    return datetime.fromtimestamp(int(sde), UTC) if sde.isdigit() else None
