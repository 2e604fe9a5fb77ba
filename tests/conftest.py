"""Shared fixtures. Prefect settings are fixed here, before anything imports Prefect."""

from __future__ import annotations

import os
import shutil
import tempfile

_PREFECT_HOME = tempfile.mkdtemp(prefix="clap-prefect-home-")
os.environ.update(
    {
        "DO_NOT_TRACK": "1",
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        "PREFECT_HOME": _PREFECT_HOME,
        "PREFECT_RESULTS_LOCAL_STORAGE_PATH": os.path.join(_PREFECT_HOME, "results"),
        "PREFECT_LOGGING_LEVEL": "WARNING",
        # commands run in-process under the test harness or Prefect's ephemeral API, never a shared background
        # server (tests/orchestration/test_prefect_server.py starts that one itself)
        "CLAP_PREFECT_SERVER": "ephemeral",
    }
)

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from clap.navsim.sample import SampleDataset, write_sample  # noqa: E402


@pytest.fixture(scope="session")
def prefect_harness():
    """One Prefect test server for every flow test (starting one costs seconds)."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=90):
        yield


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory) -> Path:
    """tests/fixtures/tiny_world.py's world (the tiny preset at 128x72, seed 3), generated once a run for every test
    module that reads it; do not modify. It lies in a folder every pytest-xdist worker of the run shares: the first
    worker to ask generates it under a lock, the others wait for it and read the same files (a world is fixed by its
    preset and seed, so one generation serves them all; each run has a folder of its own)."""
    from clap.file_lock import exclusive
    from clap.sim.world import generate_world
    from tests.fixtures.tiny_world import SEED, TINY

    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    root, done = shared / "tiny-world" / "world", shared / "tiny-world" / "complete"
    with exclusive(shared / "tiny-world.lock"):
        if not done.exists():
            if root.exists():  # a worker killed while generating it
                shutil.rmtree(root)
            generate_world(TINY, SEED, root, workers=2, show_progress=False)
            done.touch()
    return root


@pytest.fixture(scope="session")
def sample_readonly(tmp_path_factory) -> SampleDataset:
    """The demo's NAVSIM sample, written once; tests must not modify it."""
    return write_sample(tmp_path_factory.mktemp("navsim-sample"))


@pytest.fixture
def sample(tmp_path: Path) -> SampleDataset:
    """A private copy of the NAVSIM sample that a test may modify."""
    return write_sample(tmp_path / "navsim")


# The files whose tests take longest (seconds per file in `make test`, docs/benchmarks.md), heaviest first. Each
# `make test` worker takes whole files in collection order as it frees up (the Makefile turns off xdist's reorder
# by test count, which put these last: one worker ran the last of them while the other idled, 30-40 s of a run).
HEAVY_FIRST = (
    "tests/flows/test_flow_demo.py",
    "tests/harnesses/test_benchmarks.py",
    "tests/refresh/test_refresh.py",
    "tests/flows/test_flow_qwen.py",
    "tests/catalog/test_s3_catalog.py",
    "tests/flows/test_flow_labeling.py",
    "tests/refresh/test_serve.py",
    "tests/orchestration/test_prefect_server.py",
    "tests/partition/test_validation_protocol.py",
    "tests/cli/test_cli.py",
)


def pytest_collection_modifyitems(config, items):
    """A test that starts the Prefect test server is slow: the server alone takes seconds to start. The heaviest
    files run first (HEAVY_FIRST), the rest in collection order; each file's tests stay together and in order."""
    for item in items:
        if "prefect_harness" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.slow)
    rank = {path: i for i, path in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))  # node ids: rootdir-relative
