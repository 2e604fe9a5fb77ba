"""`clap serve`: the refresh served on its cron schedule against a real `prefect server start` on loopback; a run
triggered through the deployment completes, in a process the runner started."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from clap.catalog import Catalog
from tests.refresh.test_refresh import write_config

pytestmark = pytest.mark.slow


def _env(home) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "CLAP_PREFECT_SERVER")}
    env["PREFECT_HOME"] = str(home)
    return env


def _wait(predicate, timeout_s: float, what: str, proc=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"{what}: the process exited {proc.returncode}: {proc.stdout.read()}")
        time.sleep(1.0)
    pytest.fail(f"{what}: not within {timeout_s:.0f} s")


def test_serve_registers_the_schedule_and_a_triggered_run_completes(tiny_world, tmp_path):
    from prefect.client.orchestration import get_client
    from prefect.deployments import run_deployment
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from prefect.settings import PREFECT_API_AUTH_STRING

    from orchestration.server import find_server, read_auth

    home = tmp_path / "prefect"
    config = write_config(tmp_path, tiny_world, {"until": "ingest", "name": "nightly",
                                                 "schedule": {"cron": "30 2 * * *", "timezone": "Europe/Berlin"}})
    cli = [sys.executable, "-m", "clap_cli.main"]
    start = subprocess.run([*cli, "server", "start"], env=_env(home), capture_output=True, text=True, timeout=300)
    assert start.returncode == 0, start.stdout + start.stderr
    server = find_server(home)
    serve = subprocess.Popen([*cli, "serve", "--config", str(config)], env=_env(home), text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        # the server refuses clients without its auth string: this test's client sends it as every clap command does
        with temporary_settings({PREFECT_API_URL: server.url, PREFECT_API_AUTH_STRING: read_auth(home)}):
            with get_client(sync_client=True) as client:
                def deployment():
                    try:
                        return client.read_deployment_by_name("refresh/nightly")
                    except Exception:  # not registered yet
                        return None

                found = _wait(deployment, 240, "the deployment refresh/nightly", serve)
                [schedule] = found.schedules
                assert schedule.schedule.cron == "30 2 * * *" and schedule.schedule.timezone == "Europe/Berlin"
                assert found.parameters["config"]["until"] == "ingest"
                run = run_deployment("refresh/nightly", timeout=0)
                # a run of the same deployment whose parameters, set through the API for it alone, trust pickles:
                # refused inside the served run, before any stage
                config = found.parameters["config"]
                trusting = run_deployment("refresh/nightly", timeout=0, parameters={"config": {
                    **config, "sources": {**config["sources"], "trusted_pickle": True}}})

                def finished(flow_run):
                    state = client.read_flow_run(flow_run.id).state
                    return state if state is not None and state.is_final() else None

                state = _wait(lambda: finished(run), 300, "the triggered refresh run", serve)
                refused = _wait(lambda: finished(trusting), 300, "the run that trusts pickles", serve)
        assert state.is_completed(), state
        assert refused.is_failed() and "trusted_pickle: true is refused in a run of deployment" in refused.message, \
            refused
        # `clap runs` shows the run that ran, not the schedule's upcoming ones (`--state scheduled` lists those;
        # the server's scheduler makes them within its loop)
        def clap_runs(*extra):
            done = subprocess.run([*cli, "runs", "--json", *extra], env=_env(home), capture_output=True, text=True,
                                  timeout=120)
            assert done.returncode == 0, done.stdout + done.stderr
            return json.loads(done.stdout)

        upcoming = _wait(lambda: clap_runs("--state", "scheduled"), 120, "the schedule's upcoming runs")
        assert {r["state"] for r in upcoming} == {"Scheduled"}
        listed = clap_runs()
        assert [r["state"] for r in listed if r["id"] == str(run.id)] == ["Completed"], listed
        assert "Scheduled" not in {r["state"] for r in listed}
        cat = Catalog(tmp_path / "catalog")
        assert {cat.version(t) is not None for t in ("frames", "samples", "routes")} == {True}
    finally:
        serve.send_signal(signal.SIGINT)
        try:
            serve.wait(timeout=60)
        except subprocess.TimeoutExpired:
            serve.kill()
            serve.wait()
        serve.stdout.close()
        subprocess.run([*cli, "server", "stop"], env=_env(home), capture_output=True, text=True, timeout=120)
