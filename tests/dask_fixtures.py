"""A real Dask cluster on loopback for the tests: a scheduler and two worker processes (one declares a GPU), each a
`dask` command of the installed distributed package, with the Prefect API the test harness serves. Each worker has
a home of its own (HOME, PREFECT_HOME and its result storage path), as each machine of a cluster has its own disk."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def local_cluster(api_url: str, homes: Path, timeout_s: float = 120.0) -> Iterator[str]:
    """Yield the scheduler's address once both workers ("cpu", and "gpu" with resources GPU=1) have joined; the
    worker named N lives in ``homes/N``."""
    from distributed import Client

    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PREFECT_API_URL": api_url}
    env.pop("CLAP_PREFECT_SERVER", None)
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                               "--port", str(port), "--no-dashboard"], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)]
    for name, extra in (("cpu", []), ("gpu", ["--resources", "GPU=1"])):
        home = homes / name
        home.mkdir(parents=True)
        own = {**env, "HOME": str(home), "PREFECT_HOME": str(home / ".prefect"),
               "PREFECT_RESULTS_LOCAL_STORAGE_PATH": str(home / ".prefect" / "storage")}
        procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--name", name,
                                       "--nthreads", "1", "--no-dashboard", *extra], env=own,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                with Client(address, timeout=10) as client:
                    client.wait_for_workers(2, timeout=max(1.0, deadline - time.monotonic()))
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(1.0)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
