"""What the pipeline remembers between runs: state files, fingerprints, temporary names.

Each stage records ``work/state/<stage>.json`` with the fingerprint of its inputs (its
config sections, its input files, the tokens of its upstream stages, and what else its
:class:`~timelapse_velocity.pipeline.stage.Stage` adds). A stage whose fingerprint is
unchanged and whose outputs all exist is skipped.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
from pathlib import Path

from .. import __version__

log = logging.getLogger(__name__)


def file_signature(p: Path | None) -> list | None:
    """``[path, size, mtime_ns]`` of a file, ``[path, "dir"]`` of a folder, ``[path, None]``
    when it does not exist; None without a path."""
    if p is None:
        return None
    p = Path(p)
    try:
        st = p.stat()
    except OSError:
        return [str(p), None]
    if p.is_dir():
        return [str(p), "dir"]
    return [str(p), st.st_size, st.st_mtime_ns]


def content_hash(p: Path | None) -> str | None:
    """SHA-256 of a small file's bytes (a known camera: an edit that keeps size and time
    must still rerun), None without a file or when it cannot be read."""
    if p is None:
        return None
    try:
        return hashlib.sha256(Path(p).read_bytes()).hexdigest()
    except OSError:
        return None


def state_path(ctx, stage: str) -> Path:
    """``work/state/<stage>.json``."""
    return ctx.work / "state" / f"{stage}.json"


def read_state(ctx, stage: str) -> dict | None:
    """A stage's recorded state, or None before it ran (or when unreadable)."""
    p = state_path(ctx, stage)
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def summaries(ctx, names) -> dict:
    """``{stage: summary}`` of the named stages that have a state, in the order given."""
    out = {}
    for name in names:
        st = read_state(ctx, name)
        if st:
            out[name] = st.get("summary", {})
    return out


def _section_payload(project, section: str, ignore) -> dict:
    """A section's values for a fingerprint, without the ``section.key`` names of ``ignore``."""
    d = project.section_dict(section)
    for dotted in ignore:
        sec, _, key = dotted.partition(".")
        if sec == section:
            d.pop(key, None)
    return d


def fingerprint(ctx, stage) -> str:
    """Hash of everything the result of ``stage`` (a :class:`Stage`) depends on."""
    project = ctx.project
    upstream = {}
    for s in stage.upstream:
        st = read_state(ctx, s)
        upstream[s] = st.get("token") if st else None
    payload = {
        "stage": stage.name,
        "version": __version__,
        "sections": {s: _section_payload(project, s, stage.ignore) for s in stage.sections},
        "files": [file_signature(f) for f in stage.inputs(project) if f is not None],
        "upstream": upstream,
    }
    if stage.extra is not None:
        payload.update(stage.extra(ctx))
    blob = json.dumps(payload, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()


#: temporary names made by io_utils.atomic_path: ``.<target>.<8 random chars><suffix>``
#: plus the side files SQLite/GDAL may open next to them
_TEMP_NAME = re.compile(
    r"^\.(?P<target>.+)\.[a-z0-9_]{8}(?P<suffix>\.[^.-]*)?"
    r"(-journal|-wal|-shm|\.aux\.xml)?$"
)


def is_temp_name(name: str) -> bool:
    """True for the name of a temporary file left by :func:`io_utils.atomic_path`."""
    m = _TEMP_NAME.match(name)
    return bool(m) and m.group("target").endswith(m.group("suffix") or "")


def remove_stale_temp_files(out: Path) -> list[Path]:
    """Delete temporary files a killed run left under ``out`` (call with the lock held, so
    no other run can be writing them). Returns the removed paths."""
    removed = []
    if not Path(out).is_dir():
        return removed
    for dirpath, _, names in os.walk(out):
        for n in names:
            if is_temp_name(n):
                p = Path(dirpath) / n
                with contextlib.suppress(OSError):
                    p.unlink()
                    removed.append(p)
    if removed:
        log.info("removed %d temporary file(s) of an interrupted run", len(removed))
    return removed
