"""`clap runs`: recent flow runs with state, duration and the tasks that failed in them, from a real Prefect API."""

from __future__ import annotations

import json
import time

import pytest
from prefect import flow, task
from typer.testing import CliRunner

from clap_cli.main import app

pytestmark = pytest.mark.usefixtures("prefect_harness")


@task(name="label_routes")
def _label(fail: bool) -> int:
    if fail:
        raise ConnectionError("the labeling API is down")
    return 1


@task(name="ingest_log")
def _ingest() -> int:
    return 1


@flow(name="runs-probe")
def _probe(fail: bool) -> int:
    _ingest()
    return _label(fail)


def test_runs_lists_states_durations_and_the_failed_tasks():
    _probe(False)
    with pytest.raises(ConnectionError):
        _probe(True)
    runner = CliRunner()
    # Prefect 3 records task-run states through its event pipeline, after the flow run's own state: on a busy
    # server the failed task shows up a moment later, so the test waits for it (a person reading `clap runs` later
    # never sees the lag)
    deadline = time.monotonic() + 60
    while True:
        failed = runner.invoke(app, ["runs", "--state", "failed", "--json"])
        assert failed.exit_code == 0, failed.output
        rows = [r for r in json.loads(failed.output) if r["flow"] == "runs-probe"]
        if rows and rows[0]["failed"] or time.monotonic() > deadline:
            break
        time.sleep(1)
    assert len(rows) == 1 and rows[0]["state"] == "Failed" and rows[0]["failed"] == ["label_routes"]
    assert "the labeling API is down" in rows[0]["message"] and rows[0]["seconds"] >= 0
    every = [r for r in json.loads(runner.invoke(app, ["runs", "--json"]).output) if r["flow"] == "runs-probe"]
    assert [r["state"] for r in every] == ["Failed", "Completed"]  # newest first
    assert every[1]["failed"] == []
    table = runner.invoke(app, ["runs", "--limit", "5"])
    assert table.exit_code == 0 and "runs-probe" in table.output and "label_routes" in table.output
    refused = runner.invoke(app, ["runs", "--state", "broken"])
    assert refused.exit_code == 1 and "expected one of completed, failed" in refused.output
