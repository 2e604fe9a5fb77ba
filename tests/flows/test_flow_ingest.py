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



def _place_log(root: Path, split: str, name: str, to: Path, copy: bool = False) -> None:
    """Move (or copy) one log, its pickle and its sensor folder, from one NAVSIM folder to another."""
    import shutil

    for kind, suffix in (("navsim_logs", ".pkl"), ("sensor_blobs", "")):
        src, dst = root / kind / split / f"{name}{suffix}", to / kind / split / f"{name}{suffix}"
        dst.parent.mkdir(parents=True, exist_ok=True)
        if not copy:
            shutil.move(src, dst)
        elif suffix:
            shutil.copy2(src, dst)
        else:
            shutil.copytree(src, dst)


def test_an_inbox_of_uploads_joins_the_sources_in_one_commit_and_a_name_clash_is_quarantined(sample, tmp_path):
    """`sources.inbox`: the inbox's logs are ingested beside the sources' (one commit of the split, each log read
    from its own root), an empty inbox adds nothing, a new upload reruns only itself, and an upload named like a
    source log is left out with a quarantine row saying why."""
    from flows.ingest import ingest_flow

    root, split = Path(sample.root), sample.split
    inbox, held, cat = tmp_path / "inbox", tmp_path / "held", tmp_path / "cat"
    inbox.mkdir()
    go = lambda: ingest_flow(str(root), settings_for(sample), str(cat), show_progress=False,  # noqa: E731
                             inbox=str(inbox))
    everything = run(sample, tmp_path / "all").commit.n_frames
    uploaded = sample.log_names[2]
    _place_log(root, split, uploaded, held)
    first = go()  # nothing uploaded yet
    assert uploaded not in first.log_states and first.commit.n_frames < everything

    _place_log(held, split, uploaded, inbox)
    second = go()
    assert second.log_states[uploaded] == "Completed"
    assert {s for name, s in second.log_states.items() if name != uploaded} == {"Cached"}
    assert second.commit.n_frames == everything and second.commit.n_logs == 3
    frames = Catalog(cat).read_table("frames").to_pandas()
    roots = frames.groupby("log_name").sensor_root.first()
    assert roots[uploaded] == str((inbox / "sensor_blobs" / split).resolve())
    assert roots.drop(uploaded).map(lambda r: r.startswith(str(root.resolve()))).all()

    clash = sample.log_names[0]
    _place_log(root, split, clash, inbox, copy=True)
    third = go()
    assert third.commit.n_frames == everything and third.commit.n_quarantined == second.commit.n_quarantined + 1
    q = Catalog(cat).read_table("quarantine").to_pandas()
    row = q[(q.log_name == clash) & q.reason.str.contains("upload named like the source log")]
    assert len(row) == 1 and str(inbox.resolve()) in row.reason.iloc[0] and row.action.iloc[0] == "dropped_file"
    assert go().commit.written == ()  # the same clash again: nothing new to commit
