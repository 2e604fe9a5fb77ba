"""The catalog: versions, time travel, atomic writes under a killed writer, lineage, refusals."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from clap.catalog import Catalog, Lineage
from clap.catalog_spec import CatalogSpec, arrow_type
from clap.errors import CatalogError

SPEC_YAML = """
version: 1
datasets:
  events:
    kind: table
    description: toy table
    producer: tests
    partition_by: [split]
    columns:
      - {name: split, type: string, nullable: false}
      - {name: id, type: int64, nullable: false}
      - {name: value, type: float64}
      - {name: tags, type: "list<string>"}
  blobs:
    kind: files
    description: toy files
    producer: tests
"""


@pytest.fixture
def spec_path(tmp_path) -> Path:
    path = tmp_path / "catalog.yaml"
    path.write_text(SPEC_YAML)
    return path


@pytest.fixture
def cat(tmp_path, spec_path) -> Catalog:
    return Catalog(tmp_path / "data", spec=CatalogSpec.load(spec_path))


def rows(split: str, ids, value=1.0) -> pa.Table:
    ids = list(ids)
    return pa.table({"split": [split] * len(ids), "id": ids, "value": [value] * len(ids), "tags": [["a"]] * len(ids)})


def lineage(**kw) -> Lineage:
    base = dict(producer="tests.writer", code_version="0.1.0+abc", config_hash="cfg1", inputs={"frames": 3})
    base.update(kw)
    return Lineage(**base)


def test_versions_increase_and_old_versions_stay_readable(cat):
    assert cat.version("events") is None
    assert cat.write_table("events", rows("a", range(3)), lineage()) == 0
    assert cat.write_table("events", rows("a", range(5), 2.0), lineage()) == 1
    assert cat.write_table("events", rows("b", range(2)), lineage(), mode="append") == 2
    assert cat.version("events") == 2
    assert cat.read_table("events", 0).num_rows == 3
    assert cat.read_table("events", 1)["value"].to_pylist() == [2.0] * 5
    assert cat.read_table("events").num_rows == 7
    with pytest.raises(CatalogError, match="no version 9"):
        cat.read_table("events", 9)


def test_replace_where_rewrites_one_partition_only(cat):
    cat.write_table("events", pa.concat_tables([rows("a", range(3)), rows("b", range(4))]), lineage())
    cat.write_table("events", rows("a", [10]), lineage(partition={"split": "a"}), replace_where={"split": "a"})
    table = cat.read_table("events")
    assert sorted(zip(table["split"].to_pylist(), table["id"].to_pylist())) == [("a", 10)] + [("b", i) for i in range(4)]


def test_reads_return_the_declared_schema(cat):
    cat.write_table("events", rows("a", range(2)).select(["tags", "id", "value", "split"]), lineage())
    table = cat.read_table("events")
    assert table.schema.names == ["split", "id", "value", "tags"]
    assert table.schema.field("tags").type == pa.list_(pa.string())


def test_lineage_is_recorded_per_version_and_shown_in_history(cat):
    cat.write_table("events", rows("a", range(3)), lineage(config_hash="first", instruction_hashes={"labeling": "p1"}))
    cat.write_table("events", rows("a", range(3)), lineage(config_hash="second", inputs={"frames": 4}))
    assert cat.lineage("events", 0).config_hash == "first"
    assert cat.lineage("events", 0).instruction_hashes == {"labeling": "p1"}
    assert cat.lineage("events").inputs == {"frames": 4}
    history = cat.history("events")
    assert [h.version for h in history] == [1, 0]
    assert [h.lineage.config_hash for h in history] == ["second", "first"]
    assert history[0].rows_added == 3 and history[0].lineage.producer == "tests.writer"


def test_undeclared_dataset_fails_with_a_suggestion(cat):
    with pytest.raises(CatalogError, match="unknown dataset 'event'; did you mean 'events'"):
        cat.write_table("event", rows("a", [1]), lineage())
    with pytest.raises(CatalogError, match="unknown dataset 'zzz'; known: blobs, events"):
        cat.read_table("zzz")


def test_undeclared_and_missing_columns_are_refused(cat):
    with pytest.raises(CatalogError, match=r"undeclared columns \['extra'\]"):
        cat.write_table("events", rows("a", [1]).append_column("extra", pa.array([1])), lineage())
    with pytest.raises(CatalogError, match=r"missing declared columns \['tags'\]"):
        cat.write_table("events", rows("a", [1]).drop_columns(["tags"]), lineage())
    assert cat.version("events") is None


def test_nulls_in_a_non_nullable_column_are_refused(cat):
    bad = pa.table({"split": ["a"], "id": pa.array([None], pa.int64()), "value": [1.0], "tags": [[]]})
    with pytest.raises(CatalogError, match="'id' has 1 nulls but is declared non-nullable"):
        cat.write_table("events", bad, lineage())
    assert cat.version("events") is None


def test_values_that_do_not_cast_to_the_declared_type_are_refused(cat):
    bad = pa.table({"split": ["a"], "id": ["seven"], "value": [1.0], "tags": [[]]})
    with pytest.raises(CatalogError, match="cannot cast to the declared types"):
        cat.write_table("events", bad, lineage())
    assert cat.version("events") is None


def test_kind_mismatch_is_refused(cat):
    with pytest.raises(CatalogError, match="declared as files, not a table"):
        cat.write_table("blobs", rows("a", [1]), lineage())
    with pytest.raises(CatalogError, match="declared as table, not files"):
        cat.put_file("events", b"x", "bin")


def test_export_writes_plain_parquet_of_a_chosen_version(cat, tmp_path):
    cat.write_table("events", rows("a", range(3)), lineage())
    cat.write_table("events", rows("a", range(6)), lineage())
    out = tmp_path / "out" / "events_v0.parquet"
    assert cat.export("events", out, version=0) == 3
    table = pq.read_table(out)
    assert table.num_rows == 3 and table.schema.names == ["split", "id", "value", "tags"]
    assert not list(out.parent.glob(".*tmp"))


def test_files_are_content_addressed_and_idempotent(cat):
    a = cat.put_file("blobs", b"hello", "txt")
    b = cat.put_file("blobs", b"hello", "txt")
    c = cat.put_file("blobs", b"other", "txt")
    assert a == b and a.path != c.path and a.path.startswith(f"files/blobs/{a.digest[:2]}/")
    assert cat.read_file(a) == b"hello" and cat.has_file(c)
    leftovers = [p for p in Path(cat.root, "files").rglob("*") if p.name.endswith(".tmp")]
    assert leftovers == []


def test_instance_id_is_stable_and_new_after_the_catalog_is_deleted(cat):
    import shutil

    first = cat.instance_id()
    assert Catalog(cat.root, spec=cat.spec).instance_id() == first
    shutil.rmtree(cat.root)
    assert Catalog(cat.root, spec=cat.spec).instance_id() != first


@pytest.mark.parametrize("lock", ["process lock", "no lock (as between processes)"])
def test_concurrent_first_uses_of_a_catalog_agree_on_its_instance_id(tmp_path, spec_path, monkeypatch, lock):
    # Ingestion computes cache keys in worker threads, so the first use of a new
    # catalog is concurrent; an id that one thread overwrote would make that
    # thread's cached results unreachable on the next run. Without the lock the
    # threads race on the file system as separate processes would.
    import contextlib
    import threading

    import clap.catalog as catalog_module

    if lock.startswith("no lock"):
        monkeypatch.setattr(catalog_module, "_INSTANCE_ID_LOCK", contextlib.nullcontext())

    for attempt in range(30):
        root = tmp_path / f"cat{attempt}"
        barrier = threading.Barrier(8, timeout=30)
        seen: list[str] = []
        errors: list[BaseException] = []

        def first_use():
            try:
                catalog = Catalog(root, spec=CatalogSpec.load(spec_path))
                barrier.wait()
                seen.append(catalog.instance_id())
            except BaseException as exc:  # a thread's exception would otherwise vanish
                errors.append(exc)
                barrier.abort()

        threads = [threading.Thread(target=first_use) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors, errors[0]
        assert len(seen) == 8 and len(set(seen)) == 1, f"attempt {attempt}: {len(set(seen))} ids for one catalog"
        assert Catalog(root, spec=CatalogSpec.load(spec_path)).instance_id() == seen[0]
        assert not [p.name for p in root.iterdir() if p.name.endswith(".tmp")]


def test_the_instance_id_works_where_the_file_system_has_no_hard_links(tmp_path, spec_path, monkeypatch):
    import clap.catalog as catalog_module

    def no_links(src, dst):
        raise PermissionError(1, "Operation not permitted", dst)

    monkeypatch.setattr(catalog_module.os, "link", no_links)
    first = Catalog(tmp_path / "c", spec=CatalogSpec.load(spec_path)).instance_id()
    assert Catalog(tmp_path / "c", spec=CatalogSpec.load(spec_path)).instance_id() == first
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["_clap_catalog_id"]


def test_a_writer_killed_mid_write_leaves_the_previous_version_intact(cat, spec_path):
    cat.write_table("events", rows("a", range(3)), lineage(config_hash="before"))
    data_dir = Path(cat.root) / "tables" / "events"
    files_before = set(data_dir.rglob("*.parquet"))
    # The child streams large batches with a small target file size, so delta-rs
    # flushes data files, and then dies (SIGKILL-like os._exit) before it commits.
    script = textwrap.dedent(
        f"""
        import os
        import numpy as np, pyarrow as pa
        from clap.catalog import Catalog, Lineage
        from clap.catalog_spec import CatalogSpec
        cat = Catalog({cat.root!r}, spec=CatalogSpec.load({str(spec_path)!r}))
        def batches():
            rng = np.random.default_rng(0)
            for k in range(200):
                n = 50_000
                yield pa.RecordBatch.from_pydict({{
                    "split": ["a"] * n, "id": np.arange(n) + k * n, "value": rng.random(n),
                    "tags": [["x"]] * n}})
                if k == 20:
                    os._exit(9)
        cat.write_table("events", batches(), Lineage("killed", "v", "during"), target_file_size=256 * 1024)
        """
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert result.returncode == 9, result.stderr[-2000:]
    orphans = set(data_dir.rglob("*.parquet")) - files_before
    assert orphans, "the killed writer flushed no data file, so this test did not exercise a partial write"
    reopened = Catalog(cat.root, spec=cat.spec)
    assert reopened.version("events") == 0
    assert reopened.read_table("events")["id"].to_pylist() == [0, 1, 2]
    assert reopened.lineage("events").config_hash == "before"
    assert reopened.write_table("events", rows("a", [7]), lineage()) == 1


def test_spec_parsing_rejects_bad_declarations(tmp_path):
    def load(text):
        path = tmp_path / "c.yaml"
        path.write_text(text)
        return CatalogSpec.load(path)

    with pytest.raises(CatalogError, match="unknown keys"):
        load("datasets:\n  t: {kind: table, colums: []}\n")
    with pytest.raises(CatalogError, match="must declare its columns"):
        load("datasets:\n  t: {kind: table}\n")
    with pytest.raises(CatalogError, match="unknown column type"):
        load("datasets:\n  t: {kind: table, columns: [{name: a, type: decimal}]}\n")
    with pytest.raises(CatalogError, match="partition column 'b'"):
        load("datasets:\n  t: {kind: table, partition_by: [b], columns: [{name: a, type: string}]}\n")
    assert arrow_type("list<list<float64>>") == pa.list_(pa.list_(pa.float64()))


def test_a_spec_is_parsed_once_per_text_shared_read_only_and_read_again_when_the_file_changes(tmp_path, spec_path):
    import pickle

    first, again = CatalogSpec.load(spec_path), CatalogSpec.load(spec_path)
    assert again is first  # every Catalog of a process shares one parse of an unchanged file
    with pytest.raises(TypeError):
        first.datasets["events"] = first.datasets["blobs"]  # one catalog cannot change another's spec
    assert pickle.loads(pickle.dumps(first)).get("events") == first.get("events")  # a catalog sent to a worker
    spec_path.write_text(SPEC_YAML.replace("description: toy files", "description: other files"))
    changed = CatalogSpec.load(spec_path)
    assert changed is not first and changed.get("blobs").description == "other files"
    spec_path.write_text("datasets: [not a mapping]\n")
    with pytest.raises(CatalogError, match="expected a mapping"):
        CatalogSpec.load(spec_path)  # a bad edit is refused, not answered from the cache


def test_the_shipped_catalog_declares_the_ingestion_tables():
    import data_catalog

    loaded = CatalogSpec.load(str(data_catalog.spec_path()))
    for name in ("frames", "samples", "routes", "quarantine", "ingest_shards", "planners", "predictions",
                 "planner_diagnostics", "partition", "prompts"):
        assert name in loaded.datasets


def test_a_uri_root_goes_through_the_same_code_path(tmp_path, spec_path):
    cat = Catalog(f"file://{tmp_path}/uri-catalog", spec=CatalogSpec.load(spec_path))
    assert cat.root.startswith("file://")
    assert cat.write_table("events", rows("a", range(4)), lineage()) == 0
    ref = cat.put_file("blobs", b"payload", "bin")
    assert (tmp_path / "uri-catalog" / ref.path).read_bytes() == b"payload"
    assert (tmp_path / "uri-catalog" / "tables" / "events" / "_delta_log").is_dir()
    assert Catalog(tmp_path / "uri-catalog", spec=cat.spec).read_table("events").num_rows == 4


def test_latest_commit_for_stops_at_a_later_commit_that_may_have_changed_the_partition(cat):
    cat.write_table("events", rows("a", [1]), lineage(partition={"split": "a"}, content_key="k1"),
                    replace_where={"split": "a"})
    cat.write_table("events", rows("b", [2]), lineage(partition={"split": "b"}, content_key="k2"),
                    replace_where={"split": "b"})
    assert cat.latest_commit_for("events", {"split": "a"}).lineage.content_key == "k1"  # b is disjoint
    cat.write_table("events", rows("a", [3]), lineage(content_key="whole"))  # a whole-table overwrite
    assert cat.latest_commit_for("events", {"split": "a"}) is None


def test_write_returns_the_version_of_its_own_commit(cat):
    versions = [cat.write_table("events", rows("a", [k]), lineage(), mode="append") for k in range(3)]
    assert versions == [0, 1, 2]
    assert [r.commit_id is not None for r in cat.history("events")] == [True] * 3


def test_a_table_written_under_another_declaration_is_refused_with_a_reason(tmp_path):
    """A catalog from before a column was declared can be neither read nor extended as declared now."""
    import dataclasses

    cat = Catalog(tmp_path / "c")
    old_spec = cat.spec
    planners = old_spec.get("planners")
    fewer = dataclasses.replace(planners, columns=tuple(c for c in planners.columns if c.name != "trained_at"))
    old = Catalog(tmp_path / "c", spec=dataclasses.replace(old_spec, datasets={**old_spec.datasets, "planners": fewer}))
    row = {c.name: [None] for c in fewer.columns}
    row.update(backbone_hash=["h"], kind=["reference"], name=["r"], config_json=["{}"], settings_json=["{}"],
               weights_path=["p"], weights_sha256=["s"], n_parameters=[1], train_split=["pretrain"],
               train_losses=[[1.0]], train_seconds=[1.0])
    old.write_table("planners", pa.table(row), Lineage("old", "old", "old", {}), mode="append")
    with pytest.raises(CatalogError, match=r"table 'planners' .* \(lacks trained_at\): the catalog predates"):
        cat.read_table("planners")
    with pytest.raises(CatalogError, match="lacks trained_at"):
        cat.write_table("planners", pa.table({**row, "trained_at": ["2026-12-17"]}), Lineage("new", "new", "new", {}),
                        mode="append")


@pytest.mark.slow  # fresh interpreters importing the whole tree: seconds each, not the edit loop's
def test_safetensors_bytes_do_not_depend_on_the_process(tmp_path):
    """The same tensors and metadata give the same file bytes (so the same content address) in every process: the
    library writes its metadata in hash-map order, which changes between processes."""
    import subprocess
    import sys

    script = ("import sys, torch; from safetensors.torch import save; from clap.hashing import canonical_safetensors; "
              "sys.stdout.buffer.write(canonical_safetensors(save({'w': torch.arange(4.0), 'b': torch.ones(2)}, "
              "metadata={k: k * 3 for k in 'abcdefgh'})))")
    outs = {subprocess.run([sys.executable, "-c", script], capture_output=True, check=True).stdout for _ in range(3)}
    assert len(outs) == 1
    from safetensors.torch import load

    assert load(outs.pop())["w"].tolist() == [0.0, 1.0, 2.0, 3.0]
