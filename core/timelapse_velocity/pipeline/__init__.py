"""The processing pipeline: stages, artifacts, resume.

Stages run in order ``frames -> register -> stabilize -> track -> georeference ->
kinematics -> validate -> export`` (the registry of :mod:`.stages`, one module per stage).
Each writes its artifacts under ``<output_dir>/work/`` atomically and records a state file
``work/state/<stage>.json`` with the fingerprint of its inputs (:mod:`.state`). A stage
whose fingerprint is unchanged and whose artifacts all exist is skipped, so a second run
does no work and an interrupted run resumes at the stage that did not finish. A stage that
reruns gets a new token, so every stage after it reruns too.
"""

from __future__ import annotations

from .runner import (
    STAGE_SECTIONS,
    STAGE_UPSTREAM,
    STAGES,
    Context,
    NullProgress,
    StageResult,
    fingerprint,
    read_state,
    run,
    run_lock,
    run_summary,
    status,
)
from .stage import Stage
from .state import is_temp_name, remove_stale_temp_files

__all__ = [
    "STAGES",
    "STAGE_SECTIONS",
    "STAGE_UPSTREAM",
    "Context",
    "NullProgress",
    "Stage",
    "StageResult",
    "fingerprint",
    "is_temp_name",
    "read_state",
    "remove_stale_temp_files",
    "run",
    "run_lock",
    "run_summary",
    "status",
]
