"""Crash safety (issue 8): a run killed with SIGKILL in any stage and started again ends with
outputs identical to an uninterrupted run; no truncated file is ever left; the lock keeps a
second run out of the same output folder; ``--force`` reruns cleanly.

Work is shared: one uninterrupted reference run of a small scene (5 sample frames, 300 grid
points, 1 registration iteration); for each stage X the reference output folder is restored
with the states (and artifacts) of X and every later stage removed, the CLI is started, killed
while X runs, and started again.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from output_digests import digest
from scene_utils import quick_scene, requires_sample  # tests/ is on sys.path

from timelapse_velocity.pipeline import STAGES, is_temp_name

pytestmark = [pytest.mark.slow, requires_sample]

N_FRAMES = 5


def build_scene(root: Path) -> Path:
    """Small copy of the sample scene (first N_FRAMES frames) -> project.toml path."""
    return quick_scene(root, N_FRAMES)


def temp_files(out: Path) -> list[str]:
    return sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if is_temp_name(p.name))


def cli(toml: Path, *args, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "timelapse_velocity.cli", "run", str(toml), *args],
        cwd=toml.parent,
        text=True,
        **kw,
    )


def wait_for(path: Path, needle: str, proc: subprocess.Popen, timeout: float = 300) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if needle in path.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise AssertionError(
                f"run ended (rc {proc.returncode}) before {needle!r}:\n" + path.read_text()[-3000:]
            )
        time.sleep(0.005)
    raise AssertionError(f"timeout waiting for {needle!r}")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """(project.toml, reference out/ copy, reference digest, reference states)."""
    root = tmp_path_factory.mktemp("resume")
    toml = build_scene(root / "scene")
    r = subprocess.run(
        [sys.executable, "-m", "timelapse_velocity.cli", "run", str(toml), "-q"],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stderr
    ref = root / "reference_out"
    shutil.copytree(root / "scene" / "out", ref, symlinks=True)
    states = {s: json.loads((ref / "work" / "state" / f"{s}.json").read_text()) for s in STAGES}
    d = digest(ref)
    assert "velocities.gpkg" in d and "tracks3d.laz" in d and "validation.csv" in d
    return toml, ref, d, states


def restore_before(toml: Path, ref: Path, states: dict, stage: str) -> Path:
    """out/ = the reference run with ``stage`` and every later stage undone."""
    out = toml.parent / "out"
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(ref, out, symlinks=True)
    after_register = STAGES.index(stage) > STAGES.index("register")
    for s in STAGES[STAGES.index(stage) :]:
        (out / "work" / "state" / f"{s}.json").unlink()
        for o in states[s]["outputs"]:
            if after_register and o.startswith("figures/registration/"):
                continue  # written by register, only listed again by export
            (out / o).unlink(missing_ok=True)
    if not after_register:
        shutil.rmtree(out / "figures" / "registration", ignore_errors=True)
    return out


RESULTS: dict[str, dict] = {}


@pytest.mark.parametrize("stage", STAGES)
def test_kill_in_stage_then_resume_gives_identical_outputs(scene, stage, tmp_path):
    toml, ref, ref_digest, states = scene
    out = restore_before(toml, ref, states, stage)
    log = tmp_path / "stderr.txt"
    with open(log, "w") as err:
        p = cli(toml, "-v", stdout=subprocess.DEVNULL, stderr=err)
        wait_for(log, f"stage {stage}: running", p)
        # kill in the middle of the stage (half its reference duration, at most 2 s)
        time.sleep(min(0.5 * states[stage]["seconds"], 2.0))
        lock_msg = None
        if stage == "register":
            # the lock: a stopped run still holds it; a second run is refused clearly
            os.kill(p.pid, signal.SIGSTOP)
            r = subprocess.run(
                [sys.executable, "-m", "timelapse_velocity.cli", "run", str(toml), "-q"],
                capture_output=True,
                text=True,
                timeout=300,
            )
            lock_msg = r.stderr.strip()
            assert r.returncode == 1, r.stderr
            assert lock_msg.startswith(
                f"error: another run is using the output folder {out} (pid {p.pid} since "
            ), lock_msg
            assert "wait for it to finish or use another project.output_dir" in lock_msg
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=60)
    assert p.returncode == -signal.SIGKILL
    killed_done = (out / "work" / "state" / f"{stage}.json").exists()
    left = temp_files(out)
    # no partial file: everything present is identical to the reference, or a temp file
    after_kill = digest(out)
    for rel, h in after_kill.items():
        assert rel in ref_digest, f"unexpected file {rel} after the kill"
        assert h == ref_digest[rel], (
            f"{rel} differs from the reference after the kill (truncated or partial?)"
        )

    r = subprocess.run(
        [sys.executable, "-m", "timelapse_velocity.cli", "run", str(toml)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stderr
    lines = {
        ln.split()[0]: ln for ln in r.stdout.splitlines() if ln.split() and ln.split()[0] in STAGES
    }
    i = STAGES.index(stage)
    for s in STAGES[:i]:
        assert "up to date" in lines[s], (s, r.stdout)  # finished work is kept
    for s in STAGES[i + (1 if killed_done else 0) :]:
        assert "ran" in lines[s], (s, r.stdout)
    assert temp_files(out) == []  # leftovers cleaned
    got = digest(out)
    assert got.keys() == ref_digest.keys()
    diff = [k for k in got if got[k] != ref_digest[k]]
    assert diff == [], f"outputs differ from the uninterrupted run: {diff}"
    RESULTS[stage] = {
        "temp_files_left_by_kill": len(left),
        "stage_state_written": killed_done,
        "files_compared": len(got),
        "lock_message": lock_msg,
    }
    print(f"\nkill in {stage}: {RESULTS[stage]}")


def test_force_reruns_every_stage_cleanly(scene):
    toml, ref, ref_digest, states = scene
    out = toml.parent / "out"
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(ref, out, symlinks=True)
    # a leftover temp file of a crashed writer is removed by the next run
    stray = out / ".velocities.gpkg.abcd1234.gpkg"
    stray.write_bytes(b"partial")
    r = subprocess.run(
        [sys.executable, "-m", "timelapse_velocity.cli", "run", str(toml), "--force"],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stderr
    for s in STAGES:
        assert re.search(rf"^{s}\s+ran \(", r.stdout, re.M), r.stdout
    assert not stray.exists()
    got = digest(out)
    assert got == ref_digest
    tokens = {
        s: json.loads((out / "work" / "state" / f"{s}.json").read_text())["token"] for s in STAGES
    }
    assert all(tokens[s] != states[s]["token"] for s in STAGES)


def test_up_to_date_run_does_nothing(scene):
    toml, ref, ref_digest, states = scene
    out = toml.parent / "out"
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(ref, out, symlinks=True)
    r = subprocess.run(
        [sys.executable, "-m", "timelapse_velocity.cli", "run", str(toml)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    for s in STAGES:
        assert re.search(rf"^{s}\s+up to date$", r.stdout, re.M), r.stdout
    assert digest(out) == ref_digest
