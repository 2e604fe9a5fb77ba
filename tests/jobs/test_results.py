"""Where cached tasks keep their results (tasks/results.py, tasks/cache.py): a folder beside the catalog's tables,
written whole or not at all, keys confined to it, each write a commit point."""

from __future__ import annotations

import json
import types

import pytest

from clap.catalog import Catalog


def test_a_record_lands_under_the_catalog_whole_and_keys_stay_inside(tmp_path, monkeypatch):
    from tasks.results import catalog_results

    storage = catalog_results(str(tmp_path / "catalog"))
    assert storage.basepath == f"{Catalog(tmp_path / 'catalog').root}/_results"
    key = "ingest-log-" + "0" * 32
    monkeypatch.setenv("CLAP_FAULTS", json.dumps({"dir": str(tmp_path), "record": True}))
    full = storage.write_path(key, b"record", _sync=True)
    assert full == f"{storage.basepath}/{key}"
    # Prefect writes by the full path it was given back and reads by the bare key: both are the one file
    assert storage.read_path(key) == storage.read_path(full) == b"record"
    assert [p.name for p in (tmp_path / "catalog" / "_results").iterdir()] == [key]  # no temporary file left
    assert (tmp_path / "points.log").read_text().split() == ["results:ingest-log:written", "results:ingest-log:renamed"]
    for bad in ("../escape", "/etc/passwd", "a/b", f"{storage.basepath}/../x"):
        with pytest.raises(ValueError, match="is not a plain file name under"):
            storage.write_path(bad, b"x")


def test_the_cache_policy_points_the_task_run_at_its_catalog_before_the_key_is_looked_up(tmp_path):
    from prefect.results import ResultStore

    from tasks.cache import CatalogCache

    store = ResultStore()
    policy = CatalogCache(cache_key_fn=lambda context, parameters: "predict-" + "1" * 32)
    context = types.SimpleNamespace(result_store=store)
    assert policy.compute_key(context, {"catalog_root": str(tmp_path / "c")}, {}) == "predict-" + "1" * 32
    assert store.result_storage.basepath == f"{tmp_path / 'c'}/_results"


@pytest.mark.slow  # imports every task module (torch, transformers): seconds when nothing else has yet
def test_every_cached_task_of_the_refresh_keeps_its_results_with_its_catalog():
    from tasks.augment import augment_roadblock
    from tasks.cache import CatalogCache
    from tasks.train import train_and_evaluate
    from tasks.frozen import diagnose, predict
    from tasks.ingest import ingest_log
    from tasks.planner import pretrain
    from tasks.vlm import pretrain_vlm

    for task in (ingest_log, pretrain, pretrain_vlm, predict, diagnose, augment_roadblock, train_and_evaluate):
        assert isinstance(task.cache_policy, CatalogCache) and task.persist_result, task.name
