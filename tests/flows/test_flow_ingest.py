"""The ingestion flow under Prefect: cached reruns, partial reruns, recovery after a failed task."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest

import clap.navsim.staging as commit_module
from clap.catalog import Catalog
from clap.navsim.settings import IngestSettings

pytestmark = pytest.mark.usefixtures("prefect_harness")


def settings_for(sample) -> IngestSettings:
    return IngestSettings(split=sample.split, strategy="geofence", geofence=str(sample.geofence))


def run(sample, catalog_root):
    from flows.ingest import ingest_flow

    return ingest_flow(str(sample.root), settings_for(sample), str(catalog_root), show_progress=False)


def test_rerun_with_unchanged_logs_is_all_cached_and_commits_nothing(sample, tmp_path):
    first = run(sample, tmp_path / "cat")
    assert set(first.log_states.values()) == {"Completed"}
    assert first.commit.written == ("quarantine", "frames", "annotations", "samples", "routes")
    versions = {t: Catalog(tmp_path / "cat").version(t) for t in first.commit.versions}

    second = run(sample, tmp_path / "cat")
    assert set(second.log_states.values()) == {"Cached"}
    assert second.commit.written == ()
    assert {t: Catalog(tmp_path / "cat").version(t) for t in versions} == versions


def test_changing_one_log_reruns_only_that_log(sample, tmp_path):
    run(sample, tmp_path / "cat")
    changed = sample.log_names[1]
    path = Path(sample.root) / "navsim_logs" / sample.split / f"{changed}.pkl"
    frames = pickle.loads(path.read_bytes())
    frames[3]["ego_dynamic_state"] = [9.0, 0.0, 0.0, 0.0]
    path.write_bytes(pickle.dumps(frames))

    second = run(sample, tmp_path / "cat")
    assert second.log_states[changed] == "Completed"
    assert {s for name, s in second.log_states.items() if name != changed} == {"Cached"}
    assert second.commit.written and second.commit.versions["frames"] == 1
    speed = Catalog(tmp_path / "cat").read_table("frames").to_pandas().set_index("token").speed
    assert speed[frames[3]["token"]] == 9.0


def test_a_failed_log_task_commits_nothing_and_the_rerun_keeps_the_others_cached(sample, tmp_path, monkeypatch):
    broken = sample.log_names[0]
    real = commit_module.ingest_log

    def failing(path, *args, **kwargs):
        if Path(path).stem == broken:
            raise RuntimeError("simulated crash while parsing")
        return real(path, *args, **kwargs)

    monkeypatch.setattr(commit_module, "ingest_log", failing)
    with pytest.raises(RuntimeError, match="1 of 3 log tasks failed"):
        run(sample, tmp_path / "cat")
    assert Catalog(tmp_path / "cat").version("frames") is None  # nothing half-written

    monkeypatch.setattr(commit_module, "ingest_log", real)
    second = run(sample, tmp_path / "cat")
    assert second.log_states[broken] == "Completed"
    assert {s for name, s in second.log_states.items() if name != broken} == {"Cached"}
    assert second.commit.n_frames == 92


def test_a_transient_io_error_is_retried(sample, tmp_path, monkeypatch):
    real = commit_module.ingest_log
    calls = {"n": 0}

    def flaky(path, *args, **kwargs):
        calls["n"] += 1
        if Path(path).stem == sample.log_names[2] and calls.setdefault("failed", 0) == 0:
            calls["failed"] = 1
            raise OSError("stale NFS handle")
        return real(path, *args, **kwargs)

    monkeypatch.setattr(commit_module, "ingest_log", flaky)
    result = run(sample, tmp_path / "cat")
    assert calls["failed"] == 1 and calls["n"] == 4
    assert set(result.log_states.values()) == {"Completed"}
