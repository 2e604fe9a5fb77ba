"""A refresh under faults, each in real processes: SIGKILL at commit points (two kinds here; the whole set is
`python -m benchmarks.faults`), two refreshes started together on one catalog, and a disk that fills during
augmentation. Every test here is marked `faults`: `make test-faults` runs them, `make test` does not."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from benchmarks.faults import compare
from clap.catalog import Catalog
from clap.doctor import check
from tests.refresh.test_refresh import write_config

# every test here is a long fault run: make test-faults runs them, make test does not
pytestmark = [pytest.mark.slow, pytest.mark.faults]
ROOT = Path(__file__).resolve().parents[2]


def _app():
    from clap_cli.main import app

    return app


def _clap_process(config: Path, env: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "clap_cli.main", "refresh", "--config", str(config)], env=env,
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _versions(catalog: Path) -> dict[str, int | None]:
    cat = Catalog(catalog)
    return {name: cat.version(name) for name, spec in cat.spec.datasets.items() if spec.kind == "table"}


# ------------------------------------------------------------------------------------------- SIGKILL
@pytest.mark.parametrize("points, until", [
    # in the suite: a kill in ingestion, which leaves staged shards no commit names
    pytest.param("table:quarantine:streamed@1", "ingest", id="ingestion"),
    # the paid points: right after a batch was created (its id not yet recorded), and after its results were read
    pytest.param("label:batch:created@1,files:label_shards:written@1", "label", id="labeling"),
])
def test_a_refresh_killed_at_commit_points_completes_on_rerun_equal_to_an_uninterrupted_one(tiny_world, tmp_path,
                                                                                           points, until):
    from benchmarks.faults import run

    lines = []
    doc = run(tiny_world, tmp_path / "faults", points, "batch", until=until, progress=lines.append)
    print("\n".join(lines))
    assert doc["kill_points"] == len(points.split(","))
    failed = [t for t in doc["trials"] if not (t["killed"] and t["rerun_ok"] and not t["differences"]
                                               and not t["doctor_after_kill"] and not t["doctor_final"]
                                               and t["double_sent"] == 0 and not t["error"])]
    assert not failed, failed
    assert doc["survived"] == doc["kill_points"] and doc["double_sent"] == 0
    if until == "ingest":  # doctor saw what the kill left as orphans, not as damage
        assert all(t["orphans_after_kill"] for t in doc["trials"]), doc["trials"]
    else:
        assert doc["reference_requests"] > 0  # the labeling was paid for, once


# ------------------------------------------------------------------------------------ two at once
@pytest.fixture
def api_env(prefect_harness):
    """The environment of a `clap` process that reports to this session's Prefect test server."""
    from prefect.settings import PREFECT_API_URL

    env = {**os.environ, "PREFECT_API_URL": PREFECT_API_URL.value()}
    env.pop("CLAP_FAULTS", None)
    return env


@pytest.mark.parametrize("second", ["same config", "another config"])
def test_two_refreshes_started_together_one_runs_and_the_other_refuses_naming_it(tiny_world, tmp_path, api_env,
                                                                                 second):
    # the lease is taken before the first stage: ingestion alone shows who runs and who refuses
    base = {"labeling": {"labeler": "kinematic"}, "augment": None,
            "prompts": {"methods": ["frozen"]}, "until": "ingest"}
    first = write_config(tmp_path, tiny_world, base, name="a.yaml")
    other = (first if second == "same config" else
             write_config(tmp_path, tiny_world, {**base, "sources": {"splits": ["pretrain", "trainval"]}},
                          name="b.yaml"))
    procs = {"a": _clap_process(first, api_env), "b": _clap_process(other, api_env)}
    outputs = {k: p.communicate(timeout=900)[0] for k, p in procs.items()}
    codes = {k: p.returncode for k, p in procs.items()}
    assert sorted(codes.values()) == [0, 1], outputs
    loser = next(k for k, c in codes.items() if c == 1)
    said = " ".join(outputs[loser].split())
    assert "is held by refresh run" in said and "refuses to start beside it" in said, said
    holder = re.search(r"held by refresh run ([0-9a-f-]{36})", said).group(1)
    assert holder in outputs["a" if loser == "b" else "b"]  # the run it names is the one that ran
    # the winner's tables equal the same config run alone into a fresh catalog: the refused one wrote nothing
    winner = first if codes["a"] == 0 else other
    alone = tmp_path / "alone"
    values = winner.read_text().replace("catalog: catalog", f"catalog: {alone / 'catalog'}")
    solo = tmp_path / "solo.yaml"
    solo.write_text(values)
    ran = CliRunner().invoke(_app(), ["refresh", "--config", str(solo)])
    assert ran.exit_code == 0, ran.output
    assert compare(alone / "catalog", tmp_path / "catalog") == []
    assert check(Catalog(tmp_path / "catalog")).damage == ()
    # and the refused refresh, run now, goes through
    again = CliRunner().invoke(_app(), ["refresh", "--config", str(other if loser == "b" else first)])
    assert again.exit_code == 0, again.output


# -------------------------------------------------------------------------------------- a full disk
@pytest.mark.skipif(sys.platform != "linux" or os.geteuid() != 0, reason="mounting a tmpfs needs root on Linux")
@pytest.mark.usefixtures("prefect_harness")
def test_a_disk_that_fills_during_augmentation_fails_naming_the_path_and_the_rerun_completes(tiny_world, tmp_path):
    base = {"labeling": {"labeler": "kinematic"},
            "augment": {"editor": {"kind": "classical"}, "settings": {"conditions": ["rain"]}},
            "prompts": {"methods": ["frozen"]}}
    runner = CliRunner()
    before = runner.invoke(_app(), ["refresh", "--config", str(write_config(tmp_path, tiny_world,
                                                                             {**base, "until": "partition"}))])
    assert before.exit_code == 0, before.output
    config = write_config(tmp_path, tiny_world, {**base, "until": "augment"})
    edits = tmp_path / "catalog" / "augmented"
    edits.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=48k", "tmpfs", str(edits)], check=True)
    try:
        versions = _versions(tmp_path / "catalog")
        full = runner.invoke(_app(), ["refresh", "--config", str(config)])
        assert full.exit_code == 1, full.output
        said = " ".join(full.output.split())
        assert "refresh stopped at stage augment" in said and "no space left on the device of" in said, said
        squeezed = "".join(full.output.split())  # the console wraps long paths mid-word
        assert str(edits) in squeezed and "theraineditofCAM_F0offrame" in squeezed, said
        assert _versions(tmp_path / "catalog") == versions  # nothing committed
        assert check(Catalog(tmp_path / "catalog")).damage == ()
        subprocess.run(["mount", "-o", "remount,size=64m", str(edits)], check=True)  # space freed
        rerun = runner.invoke(_app(), ["refresh", "--config", str(config)])
        assert rerun.exit_code == 0, rerun.output
        cat = Catalog(tmp_path / "catalog")
        assert cat.version("augmented_frames") is not None and cat.read_table("augmented_frames").num_rows > 0
        assert check(cat).damage == ()
    finally:
        subprocess.run(["umount", "-l", str(edits)], check=False)
