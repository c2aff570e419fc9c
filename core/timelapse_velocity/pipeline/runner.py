"""Running the pipeline: the stages of the registry in order, each skipped while its
fingerprint and outputs are unchanged, under an exclusive lock on the output folder."""

from __future__ import annotations

import contextlib
import logging
import os
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from ..config import Project, replace
from ..errors import InputError, LockError
from ..io_utils import atomic_write_json
from . import state
from .stages import BY_NAME, REGISTRY

log = logging.getLogger(__name__)

#: stage names in the order they run
STAGES = tuple(s.name for s in REGISTRY)
#: config sections whose values each stage depends on
STAGE_SECTIONS = {s.name: s.sections for s in REGISTRY}
#: upstream stages whose results each stage reads (their tokens enter its fingerprint)
STAGE_UPSTREAM = {s.name: s.upstream for s in REGISTRY}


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


def read_state(ctx: Context, stage: str) -> dict | None:
    """A stage's recorded state (work/state/<stage>.json), or None before it ran."""
    return state.read_state(ctx, stage)


def fingerprint(ctx: Context, stage: str) -> str:
    """Hash of everything the named stage's result depends on."""
    return state.fingerprint(ctx, BY_NAME[stage])


@contextlib.contextmanager
def run_lock(work: Path):
    """Exclusive lock on an output folder; LockError when another run holds it."""
    import fcntl  # POSIX only

    work.mkdir(parents=True, exist_ok=True)
    lock_path = work / ".lock"
    fh = open(lock_path, "a+")
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip()
            raise LockError(
                f"another run is using the output folder {work.parent} "
                f"({holder or 'unknown process'}); wait for it to finish or use "
                "another project.output_dir"
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} since {time.strftime('%Y-%m-%dT%H:%M:%S')}")
        fh.flush()
        yield
    finally:
        with contextlib.suppress(OSError):
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
        fh.close()


def run(
    project: Project,
    *,
    stages=None,
    until: str | None = None,
    force: bool = False,
    progress: Callable[..., object] = NullProgress,
    scheduler: str | None = None,
    workers: int | None = None,
    threads: int | None = None,
) -> list[StageResult]:
    """Run the pipeline. ``stages``: names to consider (default all, in order); ``until``:
    stop after this stage; ``force``: rerun the considered stages even when up to date;
    ``scheduler``/``workers``/``threads``: override ``[compute]`` (a Dask scheduler address,
    local processes, batches at once in this process) for this run — results are identical, so
    they are not part of fingerprints.

    Returns one StageResult per considered stage (``ran`` False when skipped).
    """
    if scheduler is not None or workers is not None or threads is not None:
        changes = {"scheduler": scheduler} if scheduler is not None else {}
        if workers is not None:
            changes["workers"] = int(workers)
        if threads is not None:
            if int(threads) < 0:
                raise InputError(
                    f"expected threads >= 0 (0: one batch per core), got {threads}",
                    key="compute.threads",
                )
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
        state.remove_stale_temp_files(ctx.out)
        for name in names:
            stage = BY_NAME[name]
            fp = state.fingerprint(ctx, stage)
            st = state.read_state(ctx, name)
            outputs_ok = st is not None and all(
                (ctx.out / o).exists() for o in st.get("outputs", [])
            )
            if not force and st and st.get("fingerprint") == fp and outputs_ok:
                log.info("stage %s is up to date, skipped", name)
                results.append(StageResult(name, False, 0.0, st.get("summary", {})))
                continue
            missing = [s for s in STAGES[: STAGES.index(name)] if state.read_state(ctx, s) is None]
            if missing:
                raise InputError(
                    f"stage {name!r} needs {', '.join(missing)} first; run "
                    "without --only, or include those stages"
                )
            log.info("stage %s: running", name)
            t0 = time.perf_counter()
            outputs, summary = stage.run(ctx)
            dt_s = time.perf_counter() - t0
            rel = [str(Path(o).resolve().relative_to(ctx.out.resolve())) for o in outputs]
            atomic_write_json(
                state.state_path(ctx, name),
                {
                    "stage": name,
                    "fingerprint": state.fingerprint(ctx, stage),
                    "token": uuid.uuid4().hex,
                    "outputs": rel,
                    "seconds": round(dt_s, 3),
                    "summary": summary,
                    "finished_at": pd.Timestamp.now(tz="UTC").isoformat(),
                },
            )
            log.info("stage %s finished in %.1f s", name, dt_s)
            results.append(StageResult(name, True, dt_s, summary))
    return results


def status(project: Project) -> dict[str, str]:
    """Per stage: 'done', 'stale' (inputs changed) or 'missing'."""
    ctx = Context(project)
    out = {}
    for stage in REGISTRY:
        st = state.read_state(ctx, stage.name)
        if st is None:
            out[stage.name] = "missing"
        elif st.get("fingerprint") != state.fingerprint(ctx, stage):
            out[stage.name] = "stale"
        else:
            out[stage.name] = "done"
    return out


def run_summary(project: Project) -> dict:
    """The key numbers of a finished run (read from the stage states)."""
    return state.summaries(Context(project), STAGES)
