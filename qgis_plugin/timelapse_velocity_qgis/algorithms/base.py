"""Shared plumbing of the algorithms: names and help, and :func:`run_task`, which runs
the core work (``worker.py``) with progress, log, cancel and errors through
QgsProcessingFeedback, in QGIS's Python or in the interpreter TIMELAPSE_VELOCITY_PYTHON.

The core is imported lazily so the provider loads, and explains what to install, even when
the core or its dependencies are missing.
"""

from __future__ import annotations

import logging
import os
import warnings

from qgis.core import (
    QgsProcessingAlgorithm,
    QgsProcessingException,
    QgsProcessingOutputFolder,
    QgsProcessingOutputString,
    QgsProcessingParameterBoolean,
    QgsProcessingParameterFile,
)
from qgis.PyQt.QtGui import QIcon

from .. import deps

ICON = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "icon.png")


class FeedbackSink:
    """worker.StageProgress sink -> QgsProcessingFeedback (percent, text, canceled)."""

    def __init__(self, feedback):
        self.feedback = feedback

    def percent(self, p):
        self.feedback.setProgress(p)

    def text(self, t):
        self.feedback.setProgressText(t)

    def canceled(self):
        return self.feedback.isCanceled()


def _push(feedback, level: int, msg: str):
    if level >= logging.ERROR:
        feedback.reportError(msg)
    elif level >= logging.WARNING:
        feedback.pushWarning(msg)
    else:
        feedback.pushInfo(msg)


class _FeedbackLog(logging.Handler):
    """Log records of the core -> feedback.pushInfo / pushWarning / reportError."""

    def __init__(self, feedback):
        super().__init__(logging.INFO)
        self.feedback = feedback

    def emit(self, record):
        _push(self.feedback, record.levelno, record.getMessage())


CANCELED = "canceled; run the algorithm again to resume at the stage that did not finish"


def run_task(feedback, task: str, **kwargs) -> dict:
    """Run a worker task (see worker.TASKS) with progress, log and cancel through
    ``feedback``: in a child process when TIMELAPSE_VELOCITY_PYTHON names an interpreter,
    else in QGIS's Python. Core errors and cancel -> QgsProcessingException."""
    python = deps.external_python()
    if python:
        return _run_external(python, feedback, task, kwargs)
    return _run_inline(feedback, task, kwargs)


def _run_inline(feedback, task, kwargs):
    missing = deps.missing_dependencies()
    if missing:
        raise QgsProcessingException(deps.install_hint(missing))
    from timelapse_velocity.errors import TimelapseVelocityError

    from ..worker import TASKS, CanceledError

    logger = logging.getLogger("timelapse_velocity")
    handler, old_level = _FeedbackLog(feedback), logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            value = TASKS[task](FeedbackSink(feedback), **kwargs)
        for w in caught:
            if not issubclass(w.category, (DeprecationWarning, PendingDeprecationWarning)):
                feedback.pushWarning(str(w.message))
        return value
    except CanceledError:
        raise QgsProcessingException(CANCELED) from None
    except TimelapseVelocityError as exc:
        raise QgsProcessingException(str(exc)) from None
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old_level)


def _run_external(python, feedback, task, kwargs):
    """worker.py in ``python``; JSON lines on stdout -> feedback; cancel kills the child."""
    import json
    import queue
    import subprocess
    import threading

    from .. import worker

    request = json.dumps({"task": task, "kwargs": kwargs}, default=str)
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONUNBUFFERED="1")
    env.pop("PYTHONHOME", None)
    try:
        proc = subprocess.Popen(
            [python, worker.__file__],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            creationflags=getattr(subprocess, "CREATE_NO_WINDOW", 0),
        )
        proc.stdin.write(request)  # stdin: a survey layer can exceed the argv size limit
        proc.stdin.close()
    except OSError as exc:
        raise QgsProcessingException(
            f"TIMELAPSE_VELOCITY_PYTHON={python}: cannot start it ({exc})"
        ) from None
    lines, err = queue.Queue(), []
    threading.Thread(
        target=lambda: [lines.put(x) for x in proc.stdout] + [lines.put(None)], daemon=True
    ).start()
    threading.Thread(target=lambda: err.extend(proc.stderr), daemon=True).start()
    result, error = None, None
    while True:
        if feedback.isCanceled():
            proc.kill()
            proc.wait()
            raise QgsProcessingException(CANCELED)
        try:
            line = lines.get(timeout=0.2)
        except queue.Empty:
            continue
        if line is None:
            break
        try:
            ev = json.loads(line)
        except ValueError:
            feedback.pushInfo(line.rstrip())
            continue
        kind = ev.get("event")
        if kind == "progress":
            if "percent" in ev:
                feedback.setProgress(ev["percent"])
            if "text" in ev:
                feedback.setProgressText(ev["text"])
        elif kind == "log":
            _push(feedback, int(ev.get("level", logging.INFO)), ev.get("message", ""))
        elif kind == "result":
            result = ev.get("value")
        elif kind == "error":
            error = ev
    rc = proc.wait()
    if error is not None:
        if not error.get("known"):
            feedback.reportError(error.get("traceback", ""))
        raise QgsProcessingException(error.get("message", "the worker failed"))
    if rc != 0 or result is None:
        tail = "".join(err)[-2000:]
        raise QgsProcessingException(
            f"{python} {worker.__file__} exited with code {rc}; "
            f"stderr: {tail}\n{deps.install_hint_external(python)}"
        )
    return result


class TimelapseAlgorithm(QgsProcessingAlgorithm):
    """Base of the provider's algorithms: names, group, help and instance creation."""

    NAME = ""
    DISPLAY_NAME = ""
    HELP = ""
    GROUP, GROUP_ID = "Pipeline", "pipeline"
    #: the outputs filled from the result of the algorithm's task: {output name: result key}
    TASK_OUTPUTS: dict = {}

    def name(self):
        return self.NAME

    def displayName(self):  # noqa: N802 (QGIS API name)
        return self.DISPLAY_NAME

    def group(self):
        return self.GROUP

    def groupId(self):  # noqa: N802
        return self.GROUP_ID

    def shortHelpString(self):  # noqa: N802
        return self.HELP

    def icon(self):
        return QIcon(ICON) if os.path.isfile(ICON) else super().icon()

    def createInstance(self):  # noqa: N802
        return type(self)()

    def task_outputs(self, res: dict) -> dict:
        """The algorithm's outputs from its task's result ``res`` (:data:`TASK_OUTPUTS`)."""
        return {name: res[key] for name, key in self.TASK_OUTPUTS.items()}

    def project_file(self, parameters, key, context, optional=False) -> str:
        """The path of a project.toml parameter ('' when optional and not given)."""
        path = self.parameterAsFile(parameters, key, context)
        if not path and not optional:
            raise QgsProcessingException(f"{key}: expected the path of a project.toml")
        return path or ""


class StageAlgorithm(TimelapseAlgorithm):
    """Run a project up to the fixed stage ``UNTIL``; outputs the folder and a summary."""

    PROJECT = "PROJECT"
    FORCE = "FORCE"
    OUTPUT_DIR = "OUTPUT_DIR"
    SUMMARY = "SUMMARY"
    UNTIL = "export"

    def initAlgorithm(self, config=None):  # noqa: N802
        self.addParameter(
            QgsProcessingParameterFile(
                self.PROJECT, "Project file (project.toml)", extension="toml"
            )
        )
        self.addParameter(
            QgsProcessingParameterBoolean(
                self.FORCE, "Rerun stages that are up to date", defaultValue=False
            )
        )
        self.addOutput(QgsProcessingOutputFolder(self.OUTPUT_DIR, "Output folder"))
        self.addOutput(QgsProcessingOutputString(self.SUMMARY, "Summary (JSON)"))
        self.add_stage_outputs()

    def add_stage_outputs(self):
        """Subclasses add the outputs of their stage."""

    def stage_outputs(self, output_dir, summary: dict) -> dict:
        """Subclasses return the values of their stage's outputs (``output_dir``: Path)."""
        return {}

    def until(self, parameters, context) -> str:
        return self.UNTIL

    def processAlgorithm(self, parameters, context, feedback):  # noqa: N802
        import json
        from pathlib import Path

        res = run_task(
            feedback,
            "run_stages",
            project_file=self.project_file(parameters, self.PROJECT, context),
            until=self.until(parameters, context),
            force=self.parameterAsBool(parameters, self.FORCE, context),
        )
        for line in res["summary_text"].splitlines():
            feedback.pushInfo(line)
        out = {
            self.OUTPUT_DIR: res["output_dir"],
            self.SUMMARY: json.dumps(res["summary"], default=str),
        }
        out.update(self.stage_outputs(Path(res["output_dir"]), res["summary"]))
        return out
