"""Run one child process of a benchmark and measure it; summarise repeated measurements
(shared by the bench scripts)."""

from __future__ import annotations

import os
import statistics
import subprocess
import tempfile
import time
from pathlib import Path


def run_timed(cmd: list[str], timeout: float, cwd: Path) -> dict:
    """Run ``cmd``; kill it after ``timeout`` s. -> dict ``rc`` (exit code or "timeout"),
    ``wall_s``, ``rusage`` (os.wait4's, of that one process), ``stderr_tail`` (last 600
    characters; stderr goes to a temporary file, so a chatty child cannot block on a full
    pipe)."""
    t0 = time.perf_counter()
    timed_out = False
    with tempfile.TemporaryFile() as err:
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, cwd=cwd)
        deadline = t0 + timeout
        while True:
            pid, status, ru = os.wait4(p.pid, os.WNOHANG)
            if pid:
                break
            if time.perf_counter() > deadline:
                p.kill()
                pid, status, ru = os.wait4(p.pid, 0)
                timed_out = True
                break
            time.sleep(0.05)
        wall = time.perf_counter() - t0
        err.seek(0)
        tail = err.read().decode(errors="replace")[-600:]
    return {
        "rc": "timeout" if timed_out else os.waitstatus_to_exitcode(status),
        "wall_s": round(wall, 3),
        "rusage": ru,
        "stderr_tail": tail,
    }


def stats(values: list[float], unit: str = "s") -> dict:
    """Median, min, max of repeated measurements."""
    return {
        "median": round(statistics.median(values), 4),
        "min": round(min(values), 4),
        "max": round(max(values), 4),
        "runs": len(values),
        "unit": unit,
        "values": [round(v, 4) for v in values],
    }
