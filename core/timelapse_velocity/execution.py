"""Running independent batches: serially, on local processes, or on a Dask cluster.

:func:`map_batches` is the one entry point the stages use. Whatever runs the tasks, the
results come back in task order, so a stage's output is identical to a serial run.

* ``workers == 1`` and no scheduler: a plain loop in this process (no pickling), or with
  ``threads > 1`` that many tasks at once in threads of this process (for tasks whose work
  releases the GIL - the KLT tracker's kernels, OpenCV, image decoding - and whose ``fn``
  is thread-safe).
* ``workers > 1``: a ``concurrent.futures.ProcessPoolExecutor`` with the *spawn* start
  method (safe with threads, OpenCV and PyTorch); ``fn`` and the tasks must be picklable
  (``fn`` a module-level function); each worker's native thread pools get cores / workers
  threads.
* ``scheduler`` (``"tcp://host:8786"``): a ``dask.distributed.Client`` connected to an
  existing cluster; each task becomes one Dask task, progress is reported as tasks finish on
  the cluster. The workers need the same ``timelapse_velocity`` version installed and must
  be able to read the image files under the same paths (shared file system).

:func:`in_background` runs one call in a thread of its own beside the caller's work (the
export's figures while its layers are written).
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import multiprocessing
import os
import sys
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from typing import Any

from .errors import DependencyError, InputError

log = logging.getLogger(__name__)

#: ``progress(done, total)`` is called after every finished task
Progress = Callable[[int, int], Any]


def map_batches(
    fn: Callable[[Any], Any],
    tasks: Iterable[Any],
    *,
    scheduler: str | None = None,
    workers: int = 1,
    threads: int = 1,
    progress: Progress | None = None,
) -> list:
    """``[fn(t) for t in tasks]`` run serially (``threads`` tasks at once in this process),
    on ``workers`` local processes or on the Dask cluster at ``scheduler``; results in task
    order. The first task error is re-raised."""
    tasks = list(tasks)
    if workers is None:
        workers = 1
    if int(workers) < 1:
        raise InputError(f"expected workers >= 1, got {workers}", key="compute.workers")
    if threads is None:
        threads = 1
    if int(threads) < 1:
        raise InputError(f"expected threads >= 1, got {threads}", key="compute.threads")
    if not tasks:
        return []
    if scheduler:
        return _map_dask(fn, tasks, scheduler, progress)
    if int(workers) == 1 or len(tasks) == 1:
        if int(threads) > 1 and len(tasks) > 1:
            return _map_threads(fn, tasks, min(int(threads), len(tasks)), progress)
        return _map_serial(fn, tasks, progress)
    return _map_processes(fn, tasks, min(int(workers), len(tasks)), progress)


@contextlib.contextmanager
def in_background(fn, *args, name: str = "background", **kwargs):
    """``fn(*args, **kwargs)`` in a thread of its own while the with-block runs: yields its
    Future (``result()`` returns its value or raises its exception); leaving the block waits
    for it. For work that releases the GIL (OpenCV, torch, GDAL) or Python the caller does
    not run meanwhile."""
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix=name) as pool:
        yield pool.submit(fn, *args, **kwargs)


def auto_threads(workers: int = 1) -> int:
    """Tasks at once per process when ``[compute] threads`` is 0 (auto): the cores left to
    each of ``workers`` processes (at least 1)."""
    return max(1, (os.cpu_count() or 1) // max(1, int(workers or 1)))


def _map_serial(fn, tasks: Sequence, progress: Progress | None) -> list:
    out = []
    for t in tasks:
        out.append(fn(t))
        if progress:
            progress(len(out), len(tasks))
    return out


def _map_threads(fn, tasks: Sequence, threads: int, progress: Progress | None) -> list:
    """Tasks in ``threads`` threads, started in task order (at most ``threads`` in flight,
    so memory stays that of ``threads`` tasks)."""
    log.info("running %d tasks in %d threads", len(tasks), threads)
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="batch") as pool:
        return _gather(pool, fn, tasks, progress)


def _map_processes(fn, tasks: Sequence, workers: int, progress: Progress | None) -> list:
    log.info("running %d tasks on %d local processes", len(tasks), workers)
    ctx = multiprocessing.get_context("spawn")
    exe = _python_executable()
    if exe:
        ctx.set_executable(exe)
    threads = auto_threads(workers)
    with ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=_share_cores, initargs=(threads,)
    ) as pool:
        return _gather(pool, fn, tasks, progress)


def _gather(pool, fn, tasks: Sequence, progress: Progress | None) -> list:
    """Submit every task to a concurrent.futures pool -> results in task order; progress as
    they finish; on the first error the tasks not started are cancelled and it is raised."""
    results: list = [None] * len(tasks)
    futures = {pool.submit(fn, t): i for i, t in enumerate(tasks)}
    try:
        for n, fut in enumerate(as_completed(futures), 1):
            results[futures[fut]] = fut.result()
            if progress:
                progress(n, len(tasks))
    except BaseException:
        for f in futures:
            f.cancel()
        raise
    return results


def _share_cores(threads: int) -> None:
    """Worker start-up: native thread pools (OpenCV, OpenMP/BLAS, torch) get ``threads``
    threads each, so that the workers together do not oversubscribe the cores; freed memory
    is kept for reuse (:func:`tune_allocator`)."""
    tune_allocator()
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))
    try:
        import cv2  # in the workers only: this module stays free of numpy / OpenCV

        cv2.setNumThreads(threads)
    except ImportError:  # pragma: no cover - OpenCV is a declared dependency
        pass


#: glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


def tune_allocator(threshold: int = 1 << 30) -> bool:
    """Keep freed memory for reuse instead of returning it to the system (glibc: the same
    as ``MALLOC_MMAP_THRESHOLD_=threshold MALLOC_TRIM_THRESHOLD_=threshold``). A frame-sized
    array allocated afresh costs ~1 ms of page faults per 3 MB, and the trackers allocate
    dozens per frame. No-op (False) off glibc or when either variable is already set."""
    if not sys.platform.startswith("linux") or any(
        v in os.environ for v in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")
    ):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(
            libc.mallopt(_M_MMAP_THRESHOLD, int(threshold))
            and libc.mallopt(_M_TRIM_THRESHOLD, int(threshold))
        )
    except (OSError, AttributeError):  # not glibc (musl, ...)
        return False


def _python_executable() -> str | None:
    """A Python interpreter for spawned workers when this process is not one (embedded in
    QGIS, ``sys.executable`` is the QGIS binary); None to keep multiprocessing's default."""
    if "python" in os.path.basename(sys.executable).lower():
        return None
    for cand in (
        getattr(sys, "_base_executable", ""),
        os.path.join(sys.exec_prefix, "bin", "python3"),
        os.path.join(sys.exec_prefix, "python.exe"),
    ):
        if cand and "python" in os.path.basename(cand).lower() and os.path.isfile(cand):
            return cand
    return None


def dask_client(scheduler):
    """A ``dask.distributed.Client`` for an address (or the object itself when it is already
    a Client). Raises DependencyError without dask, InputError when it cannot connect."""
    try:
        from distributed import Client
    except ImportError as exc:  # pragma: no cover - dask is a declared dependency
        raise DependencyError(
            "Dask execution needs dask.distributed: pip install 'dask[distributed]'"
        ) from exc
    if isinstance(scheduler, Client):
        return scheduler, False
    try:
        return Client(scheduler, timeout="20s", set_as_default=False), True
    except (OSError, TimeoutError) as exc:
        raise InputError(
            f"cannot connect to the Dask scheduler {scheduler!r}: {exc}; expected "
            "the address of a running dask scheduler (tcp://host:8786)",
            key="compute.scheduler",
        ) from exc


def _map_dask(fn, tasks: Sequence, scheduler, progress: Progress | None) -> list:
    from distributed import as_completed as dask_as_completed

    client, own = dask_client(scheduler)
    try:
        n_workers = len(client.scheduler_info().get("workers", {}))
        log.info(
            "running %d tasks on the Dask cluster %s (%d workers)",
            len(tasks),
            getattr(client.scheduler, "address", scheduler),
            n_workers,
        )
        futures = [client.submit(fn, t, pure=False) for t in tasks]
        index = {f.key: i for i, f in enumerate(futures)}
        results: list = [None] * len(tasks)
        try:
            for n, fut in enumerate(dask_as_completed(futures, loop=client.loop), 1):
                results[index[fut.key]] = fut.result()
                if progress:
                    progress(n, len(tasks))
        except BaseException:
            client.cancel(futures)
            raise
        return results
    finally:
        if own:
            client.close()
