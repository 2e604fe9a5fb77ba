"""Worker processes for compute-bound tasks.

Prompt training is thousands of small torch steps whose Python between the
kernels needs the GIL. Run in a Prefect worker thread, it shares the GIL with
the in-process API server and the engine's threads and took twice as long as
the same job alone (docs/benchmarks.md); in a worker process it runs at full
speed. The pool is spawned once per flow process and reused by every task.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import threading
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

_lock = threading.Lock()
_pool: ProcessPoolExecutor | None = None
N_WORKERS = 2  # two single-threaded workers beat one two-threaded one on 2 cores (docs/benchmarks.md)


def _init_worker(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def pool() -> ProcessPoolExecutor:
    global _pool
    with _lock:
        if _pool is None:
            workers = max(1, min(N_WORKERS, os.cpu_count() or 1))
            threads = max(1, (os.cpu_count() or 1) // workers)
            _pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                        initializer=_init_worker, initargs=(threads,))
        return _pool


def _in_dask_worker() -> bool:
    if "distributed" not in sys.modules:  # never imported: this is no Dask worker
        return False
    from distributed import get_worker

    try:
        get_worker()
    except ValueError:
        return False
    return True


def _in_ray_worker() -> bool:
    if "ray" not in sys.modules:
        return False
    import ray

    # a driver (the refresh's own process) is SCRIPT_MODE; a task's process on a node is WORKER_MODE
    return ray.is_initialized() and ray.get_runtime_context().worker.mode == ray.WORKER_MODE


def _inline(fn, *args):
    """``fn(*args)`` here, with the thread count a pool worker would have: a Dask or Ray worker process is already
    the worker process, and its results must equal a local run's (torch's kernels depend on the thread count)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(1, min(N_WORKERS, os.cpu_count() or 1))))
    try:
        return fn(*args)
    finally:
        torch.set_num_threads(before)


def run_in_worker(fn, *args):
    """``fn(*args)`` in a worker process; a pool broken by a dead worker is replaced for the next call. On a Dask
    worker (``--runner dask``) or a Ray worker (``--runner ray``) it runs in place: the cluster is the pool."""
    global _pool
    if _in_dask_worker() or _in_ray_worker():
        return _inline(fn, *args)
    current = pool()
    try:
        return current.submit(fn, *args).result()
    except BrokenProcessPool:
        with _lock:
            if _pool is current:  # another thread may already have replaced it
                _pool = None
        current.shutdown(wait=False, cancel_futures=True)
        raise


def shutdown_pool() -> None:
    """Stop the worker processes (the next call spawns new ones, which see the environment of that moment)."""
    global _pool
    with _lock:
        current, _pool = _pool, None
    if current is not None:
        current.shutdown(wait=True, cancel_futures=True)
