"""The processing pipeline: stages, artifacts, resume.

Stages run in order ``frames -> register -> stabilize -> track -> georeference ->
kinematics -> validate -> export``. Each writes its artifacts under ``<output_dir>/work/``
atomically and records a state file ``work/state/<stage>.json`` with the fingerprint of its
inputs (its config sections, its input files, the tokens of the upstream stages). A stage
whose fingerprint is unchanged and whose artifacts all exist is skipped, so a second run does
no work and an interrupted run resumes at the stage that did not finish. A stage that reruns
gets a new token, so every stage after it reruns too.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import re
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

from . import __version__
from .config import Project
from .errors import InputError, LockError
from .io_utils import atomic_write_json, write_parquet

log = logging.getLogger(__name__)

STAGES = ("frames", "register", "stabilize", "track", "georeference", "kinematics",
          "validate", "export")

#: config sections whose values each stage depends on
STAGE_SECTIONS = {
    "frames": ("images",),
    "stabilize": ("images", "zones"),
    "register": ("camera", "pointcloud", "registration", "project", "zones"),
    "track": ("tracking", "zones", "validation"),
    "georeference": ("registration",),
    "kinematics": ("zones", "kinematics"),
    "validate": ("validation",),
    "export": ("export", "project"),
}


class NullProgress:
    """A progress sink that does nothing (the default outside the CLI)."""

    def __init__(self, *a, **k):
        pass

    def update(self, n=1):
        pass

    def close(self):
        pass


@dataclass
class Context:
    """What a stage needs: the project, folders, a logger and a progress factory."""

    project: Project
    progress: Callable[..., object] = NullProgress
    cache: dict = field(default_factory=dict)
    force: bool = False  # recompute, ignoring per-frame / per-batch caches

    @property
    def work(self) -> Path:
        return self.project.work_dir

    @property
    def out(self) -> Path:
        return self.project.output_dir

    def path(self, name: str) -> Path:
        return self.work / name


@dataclass
class StageResult:
    name: str
    ran: bool
    seconds: float
    summary: dict


# ----------------------------------------------------------------------------- helpers


def _file_signature(p: Path | None) -> list | None:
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


def _content_hash(p: Path | None) -> str | None:
    """SHA-256 of a small file's bytes (a known camera: an edit that keeps size and time
    must still rerun), None without a file or when it cannot be read."""
    if p is None:
        return None
    try:
        return hashlib.sha256(Path(p).read_bytes()).hexdigest()
    except OSError:
        return None


def _images_signature(project: Project) -> str:
    from .frames import list_images

    h = hashlib.sha256()
    try:
        for p in list_images(project.images.dir, project.images.pattern):
            st = p.stat()
            h.update(f"{p.name}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    except InputError:
        h.update(b"missing")
    return h.hexdigest()


def _input_files(project: Project, stage: str) -> list:
    pc, val = project.pointcloud, project.validation
    files = {
        "frames": [],
        "stabilize": [project.images.mask],
        "register": [pc.path, pc.dem, pc.orthophoto, project.registration.gcps,
                     project.images.mask, project.zones.path, project.camera.file],
        "track": [project.tracking.points, project.zones.path, project.tracking.checkpoint]
                 + [s.path for s in val.sources()],
        "kinematics": [project.zones.path],
        "validate": [s.path for s in val.sources()] + [s.path for s in val.reference],
    }.get(stage, [])
    return [_file_signature(f) for f in files if f is not None]


def _state_path(ctx: Context, stage: str) -> Path:
    return ctx.work / "state" / f"{stage}.json"


def read_state(ctx: Context, stage: str) -> dict | None:
    p = _state_path(ctx, stage)
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None


#: upstream stages whose results each stage reads (their tokens enter its fingerprint).
#: ``register`` reads only the reference frame (see :func:`_reference_signature`), so new
#: images do not re-register the camera.
STAGE_UPSTREAM = {
    "frames": (),
    "stabilize": ("frames", "register"),   # the moving zones are masked via the rendering
    "register": (),
    "track": ("frames", "stabilize", "register"),
    "georeference": ("register", "track"),
    "kinematics": ("georeference",),
    "validate": ("georeference", "kinematics"),
    "export": ("frames", "stabilize", "register", "track", "georeference", "kinematics",
               "validate"),
}


def _reference_signature(ctx: Context):
    """File signature of the reference frame (from frames.parquet), or None before frames."""
    try:
        import pandas as pd

        from .stages import load_frames, reference_index

        frames = load_frames(ctx)
        return _file_signature(Path(frames.at[reference_index(ctx, frames), "path"]))
    except (OSError, KeyError, ValueError, InputError, ImportError):
        return None


def _section_payload(project: Project, stage: str, section: str) -> dict:
    """A section's values for a stage's fingerprint; the reference series
    (``validation.reference``) are read by the validate stage only, so they do not rerun
    tracking."""
    d = project.section_dict(section)
    if section == "validation" and stage != "validate":
        d.pop("reference", None)
    return d


def fingerprint(ctx: Context, stage: str) -> str:
    """Hash of everything the stage's result depends on."""
    project = ctx.project
    upstream = {}
    for s in STAGE_UPSTREAM[stage]:
        st = read_state(ctx, s)
        upstream[s] = st.get("token") if st else None
    payload = {
        "stage": stage,
        "version": __version__,
        "sections": {s: _section_payload(project, stage, s) for s in STAGE_SECTIONS[stage]},
        "files": _input_files(project, stage),
        "upstream": upstream,
    }
    if stage == "frames":
        payload["images"] = _images_signature(project)
    if stage == "register":
        im = project.images
        payload["reference"] = [_reference_signature(ctx), im.reference, im.banner_rows]
        payload["camera_file"] = _content_hash(project.camera.file)
    blob = json.dumps(payload, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()


@contextlib.contextmanager
def run_lock(work: Path):
    """Exclusive lock on an output folder; LockError when another run holds it."""
    import fcntl

    work.mkdir(parents=True, exist_ok=True)
    lock_path = work / ".lock"
    fh = open(lock_path, "a+")
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip()
            raise LockError(f"another run is using the output folder {work.parent} "
                            f"({holder or 'unknown process'}); wait for it to finish or use "
                            "another project.output_dir") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} since {time.strftime('%Y-%m-%dT%H:%M:%S')}")
        fh.flush()
        yield
    finally:
        with contextlib.suppress(OSError):
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
        fh.close()


#: temporary names made by io_utils.atomic_path: ``.<target>.<8 random chars><suffix>``
#: plus the side files SQLite/GDAL may open next to them
_TEMP_NAME = re.compile(r"^\.(?P<target>.+)\.[a-z0-9_]{8}(?P<suffix>\.[^.-]*)?"
                        r"(-journal|-wal|-shm|\.aux\.xml)?$")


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


# ----------------------------------------------------------------------------- running


def run(project: Project, *, stages=None, until: str | None = None, force: bool = False,
        progress: Callable[..., object] = NullProgress, scheduler: str | None = None,
        workers: int | None = None, threads: int | None = None) -> list[StageResult]:
    """Run the pipeline. ``stages``: names to consider (default all, in order); ``until``:
    stop after this stage; ``force``: rerun the considered stages even when up to date;
    ``scheduler``/``workers``/``threads``: override ``[compute]`` (a Dask scheduler address,
    local processes, batches at once in this process) for this run — results are identical, so
    they are not part of fingerprints.

    Returns one StageResult per considered stage (``ran`` False when skipped).
    """
    from . import stages as stage_impl

    if scheduler is not None or workers is not None or threads is not None:
        from .config import replace

        changes = {"scheduler": scheduler} if scheduler is not None else {}
        if workers is not None:
            changes["workers"] = int(workers)
        if threads is not None:
            if int(threads) < 0:
                raise InputError(f"expected threads >= 0 (0: one batch per core), got {threads}",
                                 key="compute.threads")
            changes["threads"] = int(threads)
        project = replace(project, "compute", **changes)

    names = list(STAGES)
    if until is not None:
        if until not in STAGES:
            raise InputError(f"unknown stage {until!r}; expected one of {', '.join(STAGES)}")
        names = names[: STAGES.index(until) + 1]
    if stages is not None:
        bad = [s for s in stages if s not in STAGES]
        if bad:
            raise InputError(f"unknown stage(s) {bad}; expected some of {', '.join(STAGES)}")
        names = [s for s in names if s in stages]
    ctx = Context(project, progress=progress, force=force)
    results = []
    with run_lock(ctx.work):
        remove_stale_temp_files(ctx.out)
        for name in names:
            fp = fingerprint(ctx, name)
            state = read_state(ctx, name)
            outputs_ok = state is not None and all(
                (ctx.out / o).exists() for o in state.get("outputs", []))
            if not force and state and state.get("fingerprint") == fp and outputs_ok:
                log.info("stage %s is up to date, skipped", name)
                results.append(StageResult(name, False, 0.0, state.get("summary", {})))
                continue
            missing = [s for s in STAGES[: STAGES.index(name)] if read_state(ctx, s) is None]
            if missing:
                raise InputError(f"stage {name!r} needs {', '.join(missing)} first; run "
                                 "without --only, or include those stages")
            log.info("stage %s: running", name)
            t0 = time.perf_counter()
            outputs, summary = getattr(stage_impl, f"stage_{name}")(ctx)
            dt_s = time.perf_counter() - t0
            rel = [str(Path(o).resolve().relative_to(ctx.out.resolve())) for o in outputs]
            atomic_write_json(_state_path(ctx, name), {
                "stage": name, "fingerprint": fingerprint(ctx, name), "token": uuid.uuid4().hex,
                "outputs": rel, "seconds": round(dt_s, 3), "summary": summary,
                "finished_at": pd.Timestamp.now(tz="UTC").isoformat(),
            })
            log.info("stage %s finished in %.1f s", name, dt_s)
            results.append(StageResult(name, True, dt_s, summary))
    return results


def status(project: Project) -> dict[str, str]:
    """Per stage: 'done', 'stale' (inputs changed) or 'missing'."""
    ctx = Context(project)
    out = {}
    for name in STAGES:
        st = read_state(ctx, name)
        if st is None:
            out[name] = "missing"
        elif st.get("fingerprint") != fingerprint(ctx, name):
            out[name] = "stale"
        else:
            out[name] = "done"
    return out


def run_summary(project: Project) -> dict:
    """The key numbers of a finished run (read from the stage states)."""
    ctx = Context(project)
    summary = {}
    for name in STAGES:
        st = read_state(ctx, name)
        if st:
            summary[name] = st.get("summary", {})
    return summary
