"""map_batches (serial, threads, local processes, Dask) and the track stage on a real Dask
cluster."""

from __future__ import annotations

import datetime as dt
import os
import platform
import shutil
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from timelapse_velocity.config import load_project, replace
from timelapse_velocity.errors import ConfigError, InputError
from timelapse_velocity.execution import map_batches


def _slow_square(x):
    """Later tasks finish first, so completion order differs from task order."""
    time.sleep(0.05 * (4 - x) if x < 4 else 0)
    return x * x


def _fail_on_three(x):
    if x == 3:
        raise ValueError("task 3 failed")
    return x


def test_map_batches_serial_keeps_order_and_reports_progress():
    seen = []
    out = map_batches(_slow_square, range(6), progress=lambda d, n: seen.append((d, n)))
    assert out == [0, 1, 4, 9, 16, 25]
    assert seen == [(i, 6) for i in range(1, 7)]
    assert map_batches(_slow_square, []) == []


def test_map_batches_rejects_zero_workers_and_reraises_task_errors():
    with pytest.raises(InputError, match="workers >= 1"):
        map_batches(_slow_square, [1], workers=0)
    with pytest.raises(ValueError, match="task 3 failed"):
        map_batches(_fail_on_three, range(5))


def test_map_batches_threads_keep_task_order_and_reraise_errors():
    import threading

    names = set()

    def square(x):
        names.add(threading.current_thread().name)
        return _slow_square(x)

    seen = []
    out = map_batches(square, range(6), threads=3, progress=lambda d, n: seen.append(d))
    assert out == [x * x for x in range(6)]
    assert seen == list(range(1, 7))
    assert len(names) == 3 and all(n.startswith("batch") for n in names)
    with pytest.raises(ValueError, match="task 3 failed"):
        map_batches(_fail_on_three, range(5), threads=2)
    with pytest.raises(InputError, match="threads >= 1"):
        map_batches(_slow_square, [1, 2], threads=0)


@pytest.mark.slow
def test_map_batches_processes_keep_task_order():
    seen = []
    out = map_batches(_slow_square, range(6), workers=2, progress=lambda d, n: seen.append(d))
    assert out == [x * x for x in range(6)]
    assert seen == list(range(1, 7))


def test_config_accepts_a_scheduler_address_and_rejects_a_bare_name(tmp_path, sample_dir):
    base = (sample_dir / "project.toml").read_text()
    for name in ("images", "uav_2022.laz", "zones.gpkg", "survey.csv", "gnss.csv"):
        (tmp_path / name).symlink_to(sample_dir / name)
    ok = tmp_path / "ok.toml"
    ok.write_text(
        base + '\n[compute]\nscheduler = "tcp://127.0.0.1:8786"\nworkers = 2\nthreads = 3\n'
    )
    p = load_project(ok)
    assert p.compute.scheduler == "tcp://127.0.0.1:8786" and p.compute.workers == 2
    assert p.compute.threads == 3 and load_project(sample_dir / "project.toml").compute.threads == 0
    bad = tmp_path / "bad.toml"
    bad.write_text(base + '\n[compute]\nscheduler = "myhost"\n')
    with pytest.raises(ConfigError, match="scheduler"):
        load_project(bad)


def test_cli_run_has_scheduler_and_workers_options():
    from timelapse_velocity.cli import build_parser

    a = build_parser().parse_args(
        ["run", "p.toml", "--scheduler", "tcp://127.0.0.1:8786", "--workers", "2", "--threads", "1"]
    )
    assert a.scheduler == "tcp://127.0.0.1:8786" and a.workers == 2 and a.threads == 1
    a = build_parser().parse_args(["run", "p.toml"])
    assert a.scheduler is None and a.workers is None and a.threads is None


# ----------------------------------------------------------------------------- Dask, real cluster


@pytest.fixture(scope="module")
def registered_scene(tmp_path_factory, sample_dir):
    """A copy of the sample scene, 13 weekly frames, registered and stabilised; batches of 4
    frames."""
    root = tmp_path_factory.mktemp("dask_scene")
    shutil.copytree(sample_dir, root, dirs_exist_ok=True, ignore=shutil.ignore_patterns("out"))
    project = load_project(root / "project.toml")
    project = replace(project, "images", end=dt.datetime(2022, 9, 1))
    project = replace(project, "tracking", batch_frames=4)
    from timelapse_velocity.pipeline import run

    run(project, until="stabilize")  # registered and stabilised
    return project


def _track_outputs(project, **kw):
    from timelapse_velocity.pipeline import run

    res = run(project, stages=["track", "georeference", "kinematics"], force=True, **kw)
    work = project.work_dir
    return (
        pd.read_parquet(work / "tracks.parquet"),
        pd.read_parquet(work / "velocities.parquet"),
        {r.name: r.summary for r in res},
    )


@pytest.mark.slow
def test_track_stage_on_a_dask_cluster_is_identical_to_serial(registered_scene):
    distributed = pytest.importorskip("distributed")
    tracks_serial, vel_serial, summ = _track_outputs(registered_scene, threads=1)
    assert summ["track"]["n_batches"] >= 4
    tracks_threads, vel_threads, _ = _track_outputs(registered_scene, threads=3)
    pd.testing.assert_frame_equal(tracks_serial, tracks_threads)
    pd.testing.assert_frame_equal(vel_serial, vel_threads)
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        with distributed.Client(cluster.scheduler_address) as client:
            assert len(client.scheduler_info()["workers"]) == 2
        tracks_dask, vel_dask, _ = _track_outputs(
            registered_scene, scheduler=cluster.scheduler_address
        )
    assert len(tracks_serial) > 1000 and tracks_serial["valid"].mean() > 0.5
    pd.testing.assert_frame_equal(tracks_serial, tracks_dask)
    pd.testing.assert_frame_equal(vel_serial, vel_dask)
    assert np.isfinite(vel_dask.select_dtypes("number").to_numpy(float)).any()


_RSS_AFTER_FREE = """
from pathlib import Path
import numpy as np
from timelapse_velocity.execution import tune_allocator
tuned = tune_allocator()
def rss():
    status = Path("/proc/self/status").read_text().splitlines()
    return int(next(line for line in status if line.startswith("VmRSS")).split()[1]) // 1024
a = np.ones(64 << 17)            # 64 MiB, touched
full = rss()
del a
print(tuned, full - rss())       # MiB returned to the system by the free
"""


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc", reason="glibc only"
)
def test_tune_allocator_keeps_freed_memory_for_reuse():
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}

    def run(extra):
        out = subprocess.run(
            [sys.executable, "-c", _RSS_AFTER_FREE],
            env={**env, **extra},
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split()
        return out[0], int(out[1])

    tuned, returned = run({})
    assert tuned == "True" and returned < 8  # kept: the next frame reuses it
    tuned, returned = run({"MALLOC_TRIM_THRESHOLD_": "131072"})
    assert tuned == "False" and returned > 56  # the user's setting wins: given back


def test_in_background_runs_beside_the_caller_and_reraises():
    """The call runs in another thread while the block runs (it waits for an event the
    block sets), returns its value, and its exception reaches the caller."""
    import threading

    from timelapse_velocity.execution import in_background

    started = threading.Event()
    go = threading.Event()

    def work(x):
        started.set()
        assert go.wait(10)
        return x * 2, threading.current_thread().name

    with in_background(work, 21, name="figures") as job:
        assert started.wait(10)  # already running while the block runs
        go.set()
        value, thread = job.result(timeout=10)
    assert value == 42 and thread.startswith("figures")
    with pytest.raises(ZeroDivisionError), in_background(lambda: 1 / 0) as job:
        job.result(timeout=10)
