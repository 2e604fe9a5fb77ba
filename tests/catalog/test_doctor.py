"""clap doctor on a catalog built here, then damaged one way at a time: a deleted file, a truncated file, an orphan
shard, a changed schema, a registry whose current pair is gone; --repair removes the orphan and nothing else."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pytest

import data_catalog
from deltalake import write_deltalake
from typer.testing import CliRunner

from clap.catalog import Catalog, Lineage
from clap.catalog_spec import CatalogSpec
from clap.doctor import check, repair
from clap.errors import CatalogError

SPEC = """
version: 1
datasets:
  things:
    kind: table
    description: rows that name files
    producer: tests
    partition_by: []
    columns:
      - {name: key, type: string, nullable: false}
      - {name: blob_path, type: string, nullable: false, file: catalog, digest: name}
      - {name: weights_path, type: string, nullable: true, file: catalog, digest: weights_sha256}
      - {name: weights_sha256, type: string, nullable: true}
  blobs:
    kind: files
    description: content-addressed blobs
    producer: tests
  shards:
    kind: files
    description: staged shards, named by the commit's lineage
    producer: tests
"""


def _lineage(staged=()) -> Lineage:
    return Lineage(producer="tests", code_version="t", config_hash="c", staged=tuple(staged))


@pytest.fixture
def built(tmp_path):
    """A healthy catalog: two rows naming three files, and a commit built from one staged shard."""
    spec_file = tmp_path / "catalog.yaml"
    spec_file.write_text(SPEC)
    cat = Catalog(tmp_path / "cat", spec=CatalogSpec.load(spec_file))
    a, b = cat.put_file("blobs", b"alpha" * 100, "bin"), cat.put_file("blobs", b"beta" * 100, "bin")
    weights = cat.put_file("blobs", b"weights" * 100, "safetensors")
    shard = cat.put_file("shards", b'{"rows": 2}', "json")
    cat.write_table("things", pa.table({"key": ["a", "b"], "blob_path": [a.path, b.path],
                                        "weights_path": [weights.path, None],
                                        "weights_sha256": [weights.digest, None]}), _lineage([shard.path]))
    return cat, {"a": a, "b": b, "weights": weights, "shard": shard}


def _lines(report) -> list[str]:
    return [p.line() for p in report.problems]


def test_a_healthy_catalog_has_no_problem(built):
    cat, _ = built
    report = check(cat)
    assert report.problems == () and report.tables == 1 and report.files_hashed == 3 and report.data_files == 1


def test_a_deleted_file_is_missing(built):
    cat, refs = built
    (Path(cat.root) / refs["b"].path).unlink()
    report = check(cat)
    assert _lines(report) == [f"missing: {refs['b'].path}: named by things.blob_path, and not there"]


def test_a_truncated_file_is_corrupt_by_its_hash(built):
    cat, refs = built
    path = Path(cat.root) / refs["weights"].path
    path.write_bytes(path.read_bytes()[:10])
    (line,) = _lines(check(cat))
    assert line.startswith(f"corrupt: {refs['weights'].path}: named by things.weights_path: its bytes hash to")
    assert "truncated or overwritten" in line


def test_a_truncated_data_file_is_corrupt_by_its_size(built):
    cat, _ = built
    (data,) = [p for p in (Path(cat.root) / "tables" / "things").glob("*.parquet")]
    data.write_bytes(data.read_bytes()[:50])
    (problem,) = check(cat).problems
    assert problem.kind == "corrupt" and problem.path.startswith("tables/things/") and "has 50 bytes" in problem.reason


def test_an_orphan_shard_and_a_temporary_file_are_orphans_and_repair_removes_only_them(built):
    cat, refs = built
    orphan = cat.put_file("shards", b"a run that died before its commit", "json")
    tmp = Path(cat.root) / "files" / "blobs" / "ab" / ".abc.123.tmp"
    tmp.parent.mkdir(parents=True, exist_ok=True)
    tmp.write_bytes(b"half")
    report = check(cat)
    assert report.damage == ()
    assert {p.path for p in report.orphans} == {orphan.path, str(tmp.relative_to(cat.root))}
    assert "temporary file" in next(p.reason for p in report.orphans if p.path.endswith(".tmp"))
    before = {p: p.read_bytes() for p in Path(cat.root).rglob("*") if p.is_file() and p != tmp
              and p != Path(cat.root) / orphan.path}
    assert sorted(repair(cat, report)) == sorted([orphan.path, str(tmp.relative_to(cat.root))])
    after = {p: p.read_bytes() for p in Path(cat.root).rglob("*") if p.is_file()}
    assert after == before  # every committed row, data file, referenced file and staged shard is untouched
    assert check(cat).problems == ()
    assert cat.read_table("things").num_rows == 2


def test_an_uncommitted_delta_data_file_is_an_orphan(built):
    cat, _ = built
    stray = Path(cat.root) / "tables" / "things" / "part-00000-dead-c000.snappy.parquet"
    stray.write_bytes(b"PAR1 written by a writer that died before its log entry")
    (problem,) = check(cat).problems
    assert problem.kind == "orphan" and problem.path == "tables/things/part-00000-dead-c000.snappy.parquet"


def test_a_changed_schema_is_named(built, tmp_path):
    cat, refs = built
    # another program (or an older clap) rewrites the table with a column retyped and one added
    write_deltalake(cat.table_uri("things"), pa.table({
        "key": pa.array([1, 2], pa.int64()), "blob_path": [refs["a"].path, refs["b"].path],
        "weights_path": [None, None], "weights_sha256": pa.array([None, None], pa.string()),
        "extra": ["x", "y"]}), mode="overwrite", schema_mode="overwrite")
    report = check(cat)
    (schema,) = [p for p in report.problems if p.kind == "schema"]
    assert schema.path == "tables/things"
    assert "has extra, not declared" in schema.reason and "key is int64, declared string" in schema.reason


def test_time_travel_keeps_an_older_versions_files_referenced(built):
    cat, refs = built
    c = cat.put_file("blobs", b"gamma" * 100, "bin")
    cat.write_table("things", pa.table({"key": ["c"], "blob_path": [c.path], "weights_path": [None],
                                        "weights_sha256": pa.array([None], pa.string())}), _lineage())
    # version 0's files are no longer current, but version 0 can still be read: not orphans
    assert check(cat).problems == ()


def _registry_row(sequence: int, path: str | None, outcome: str = "promoted") -> dict:
    row = {c: None for c in REGISTRY_COLUMNS}
    row.update(sequence=sequence, decided_at="2026-12-23T00:00:00+00:00", roadblock_id="rb-1", backbone_hash="b" * 16,
               action="promote", outcome=outcome, reason="test", candidate_path=path, candidate_method="clap",
               candidate_seed=0, candidate_layer=1, incumbent_method="frozen", protocol="test")
    return row


REGISTRY_COLUMNS = CatalogSpec.load(str(data_catalog.spec_path())).get("prompt_registry").column_names


def test_a_registry_whose_current_pair_is_gone_is_named(tmp_path):
    cat = Catalog(tmp_path / "cat")
    pair = cat.put_file("prompt_weights", b"pair" * 64, "safetensors")
    table = pa.Table.from_pylist([_registry_row(0, pair.path)], schema=cat.spec.get("prompt_registry").schema)
    cat.write_table("prompt_registry", table, _lineage())
    assert check(cat).problems == ()
    (Path(cat.root) / pair.path).unlink()
    (problem,) = check(cat).problems
    assert problem.kind == "registry" and problem.path == pair.path
    assert "the current pair of roadblock rb-1" in problem.reason and "not there" in problem.reason


def test_the_command_exits_by_what_it_found_and_repairs_orphans_only(tmp_path):
    from clap_cli.main import app

    cat = Catalog(tmp_path / "cat")
    weights = cat.put_file("prompt_weights", b"w" * 64, "safetensors")
    orphan = cat.put_file("label_shards", b"[]", "json")
    table = pa.Table.from_pylist([_registry_row(0, weights.path)], schema=cat.spec.get("prompt_registry").schema)
    cat.write_table("prompt_registry", table, _lineage())
    runner = CliRunner()
    found = runner.invoke(app, ["doctor", "--catalog", str(cat.root)])
    assert found.exit_code == 3, found.output  # orphans only
    assert f"orphan: {orphan.path}: no row or commit names it" in found.output
    fixed = runner.invoke(app, ["doctor", "--catalog", str(cat.root), "--repair", "--json"])
    assert fixed.exit_code == 0, fixed.output
    assert json.loads(fixed.output)["removed"] == [orphan.path] and cat.has_file(weights)
    (Path(cat.root) / weights.path).write_bytes(b"short")
    broken = runner.invoke(app, ["doctor", "--catalog", str(cat.root)])
    assert broken.exit_code == 1 and "registry:" in broken.output and "1 damaged" in broken.output


def test_a_spec_column_that_names_files_is_checked_where_it_is_declared(tmp_path):
    bad = tmp_path / "catalog.yaml"
    bad.write_text(SPEC.replace("digest: weights_sha256", "digest: weights_hash"))
    with pytest.raises(CatalogError, match="takes its digest from 'weights_hash', which is not a column"):
        CatalogSpec.load(bad)
    bad.write_text(SPEC.replace("file: catalog, digest: name", "file: elsewhere, digest: name"))
    with pytest.raises(CatalogError, match="file must be one of"):
        CatalogSpec.load(bad)


def test_journaled_answers_are_pending_never_orphans(tmp_path):
    """An answer paid for and journaled, not yet committed (a run killed before its chunk's commit): the next run
    commits it, so the doctor counts it and repair leaves it."""
    cat = Catalog(tmp_path / "cat")
    answer = Path(cat.root) / "files" / "label_journal" / "claude" / "a1.json"
    answer.parent.mkdir(parents=True)
    answer.write_text('{"answer": 1}')
    report = check(cat)
    assert report.problems == () and report.pending == 1
    assert repair(cat, report) == [] and answer.exists()


def test_a_task_result_never_moved_into_place_is_an_orphan_and_finished_results_are_not(tmp_path):
    cat = Catalog(tmp_path / "cat")
    results = Path(cat.root) / "_results"
    results.mkdir(parents=True)
    (results / "ingest-log-abc").write_bytes(b"a cached result")
    (results / ".ingest-log-def.0123.tmp").write_bytes(b"half a res")
    (problem,) = check(cat).problems
    assert problem.kind == "orphan" and problem.path == "_results/.ingest-log-def.0123.tmp"
    assert "temporary file" in problem.reason
