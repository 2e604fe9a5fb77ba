"""The catalog lease: a second holder refuses naming the first; a killed holder's lease is free for its rerun at
once; the object-store lease's log decides between two acquires by commit order."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

import pytest

from clap.catalog import Catalog
from clap.lease import CatalogHeld, Holder, hold, replay

ROOT = Path(__file__).resolve().parents[2]
T0 = datetime(2026, 12, 23, 12, 0, tzinfo=timezone.utc)


def _event(lease: str, event: str, minute: int, ttl_min: int = 15, breaks: str | None = None) -> dict:
    at = T0 + timedelta(minutes=minute)
    return {"lease_id": lease, "event": event, "holder": {"what": lease, "pid": 1, "host": "h", "since": ""},
            "at": at.isoformat(), "expires_at": (at + timedelta(minutes=ttl_min)).isoformat(), "breaks": breaks}


def test_replay_gives_the_lease_to_the_first_live_acquire_in_commit_order():
    assert replay([]) is None
    # two refreshes appended their acquires at the same moment: the commit order decides, the second is void
    assert replay([_event("a", "acquire", 0), _event("b", "acquire", 0)]).lease_id == "a"
    assert replay([_event("b", "acquire", 0), _event("a", "acquire", 0)]).lease_id == "b"
    # a renewal or release by anyone but the holder changes nothing
    assert replay([_event("a", "acquire", 0), _event("b", "release", 1)]).lease_id == "a"
    assert replay([_event("a", "acquire", 0), _event("a", "release", 1)]) is None
    assert replay([_event("a", "acquire", 0), _event("a", "release", 1), _event("b", "acquire", 2)]).lease_id == "b"
    # a lease its holder stopped renewing is free once it expired, and not before
    assert replay([_event("a", "acquire", 0), _event("b", "acquire", 10)]).lease_id == "a"
    assert replay([_event("a", "acquire", 0), _event("b", "acquire", 16)]).lease_id == "b"
    assert replay([_event("a", "acquire", 0), _event("a", "renew", 10), _event("b", "acquire", 16)]).lease_id == "a"
    # an acquire that breaks the lease of a holder known to be gone takes it at once
    assert replay([_event("a", "acquire", 0), _event("b", "acquire", 1, breaks="a")]).lease_id == "b"
    assert replay([_event("a", "acquire", 0), _event("b", "acquire", 1, breaks="x")]).lease_id == "a"


_HOLDER = """
import sys, time
from clap.catalog import Catalog
from clap.lease import hold
with hold(Catalog(sys.argv[1]), "refresh run test-holder (pid-holder)", on_object_store=sys.argv[2] == "log"):
    print("held", flush=True)
    time.sleep(600)
"""


@pytest.mark.parametrize("kind", ["file", "log"])
def test_a_second_holder_refuses_naming_the_first_and_a_killed_holder_frees_it_at_once(tmp_path, kind):
    cat = Catalog(tmp_path / "cat")
    proc = subprocess.Popen([sys.executable, "-c", _HOLDER, str(cat.root), kind], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        with pytest.raises(CatalogHeld) as refused, hold(cat, "refresh run second", on_object_store=kind == "log"):
            pass
        said = str(refused.value)
        assert f"is held by refresh run test-holder (pid-holder), pid {proc.pid} on" in said
        assert "refresh run second refuses to start beside it" in said
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        t0 = time.monotonic()
        with hold(cat, "refresh run rerun", on_object_store=kind == "log"):
            taken = time.monotonic() - t0
        assert taken < 10  # no waiting for a stale lock to time out
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
        proc.stdout.close()


def test_the_lease_is_reentrant_in_its_process_and_free_after(tmp_path):
    cat = Catalog(tmp_path / "cat")
    with hold(cat, "outer"):
        with hold(cat, "a stage flow of the same refresh"):
            pass
        assert (Path(cat.root) / "_clap_lease.json").exists()
    assert not (Path(cat.root) / "_clap_lease.json").exists()
    with hold(cat, "again", on_object_store=True):
        pass
    assert Holder.here("x").gone() is False


@pytest.mark.usefixtures("prefect_harness")
def test_a_stage_command_beside_a_running_refresh_refuses_and_writes_nothing(sample, tmp_path):
    from typer.testing import CliRunner

    from clap_cli.main import app

    cat = Catalog(tmp_path / "cat")
    proc = subprocess.Popen([sys.executable, "-c", _HOLDER, str(cat.root), "file"], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        result = CliRunner().invoke(app, ["ingest", "--navsim-root", str(sample.root), "--split", sample.split,
                                          "--catalog", str(cat.root)])
        said = " ".join(result.output.split())
        assert result.exit_code == 1 and "is held by refresh run test-holder" in said, said
        assert "ingest_flow run" in said and cat.version("frames") is None
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        proc.stdout.close()
