"""The catalog on an object store: a moto S3 server on loopback, the catalog at s3://clap/<prefix>. A refresh
ingests, plans, labels and trains prompt jobs there; export and time travel read it back; a rerun finds its cache;
and writers committing to one table at once all land, through Delta's own conflict detection."""

from __future__ import annotations

import json
import multiprocessing
import os
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pytest
import yaml
from typer.testing import CliRunner

from clap.catalog import Catalog, Lineage
from clap.catalog_spec import CatalogSpec
from clap.errors import ClapError
from clap.refresh.config import load
from tests.s3_fixtures import moto_s3
from tests.test_refresh import write_config

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def s3():
    from tasks.workers import shutdown_pool

    # prompt jobs run in worker processes spawned once per process: ones spawned before the AWS variables were set
    # would look for the real S3, and ones spawned here would keep a dead endpoint after the module
    shutdown_pool()
    with moto_s3() as env:
        yield env
    shutdown_pool()


def _app():
    from flows.cli import app

    return app


@pytest.mark.usefixtures("prefect_harness")
def test_a_refresh_writes_its_catalog_to_s3_and_reads_it_back(s3, tiny_world, tmp_path):
    import boto3

    config = write_config(tmp_path, tiny_world, {
        "catalog": "s3://clap/refresh", "report": "report", "augment": {"editor": "none"},
        "prompts": {"methods": ["frozen", "clap"]}, "until": "train"})
    runner = CliRunner()
    first = runner.invoke(_app(), ["refresh", "--config", str(config)])
    assert first.exit_code == 0, first.output
    assert not Path("s3:").exists()  # nothing went to a local folder named like the URI

    cat = Catalog("s3://clap/refresh")
    keys = [o["Key"] for o in boto3.client("s3").list_objects_v2(Bucket="clap", Prefix="refresh/")["Contents"]]
    assert "refresh/_clap_catalog_id" in keys
    assert any(k.startswith("refresh/tables/samples/_delta_log/") for k in keys)
    assert any(k.startswith("refresh/files/ingest_shards/") for k in keys)
    ev = cat.read_table("evaluation").to_pandas()
    assert {"frozen", "clap"} <= set(ev.method) and len(ev) > 0

    out = tmp_path / "samples.parquet"
    export = runner.invoke(_app(), ["catalog", "export", "samples", "--out", str(out), "--catalog", cat.root])
    assert export.exit_code == 0, export.output
    assert len(pd.read_parquet(out)) == cat.read_table("samples").num_rows > 0
    # time travel: the partition table's first version holds one source, the newest both
    history = cat.history("partition")
    first_version = min(r.version for r in history)
    assert cat.read_table("partition", version=first_version).num_rows < cat.read_table("partition").num_rows

    # nothing new: the rerun finds every log and job in the cache through the catalog's id on S3
    versions = {t: cat.version(t) for t in ("frames", "samples", "predictions", "prompts", "evaluation")}
    again = runner.invoke(_app(), ["refresh", "--config", str(config)])
    assert again.exit_code == 0, again.output
    assert {t: cat.version(t) for t in versions} == versions
    assert "0 trained" in again.output


def test_augmentation_is_refused_on_an_object_store_catalog(tiny_world, tmp_path):
    config = write_config(tmp_path, tiny_world, {"catalog": "s3://clap/x", "report": "report"})
    with pytest.raises(ClapError, match="augment.editor: edited images are written under <catalog>/augmented/"):
        load(config)
    from clap.augment.stage import local_edit_base

    with pytest.raises(ClapError, match="on an object store"):
        local_edit_base("s3://clap/x")


SPEC = {"version": 1, "datasets": {"events": {
    "kind": "table", "description": "a test table", "producer": "tests", "partition_by": ["part"],
    "columns": [{"name": "part", "type": "string", "nullable": False},
                {"name": "writer", "type": "string", "nullable": False},
                {"name": "i", "type": "int64", "nullable": False}]}}}


def _writer(root: str, spec_file: str, writer: str, n: int, mode: str, start, env: dict, report: str) -> None:
    """One process committing ``n`` times, from the moment ``start`` is set (so the writers overlap); what it
    committed and the errors it met go to ``report`` (JSON)."""
    os.environ.update(env)
    cat = Catalog(root, spec=CatalogSpec.load(spec_file))
    start.wait(60)
    committed, errors = 0, []
    for i in range(n):
        part = writer if mode == "own-partition" else "shared"
        rows = pa.table({"part": [part] * 3, "writer": [writer] * 3, "i": [i] * 3})
        lineage = Lineage(producer="tests", code_version="1", config_hash=writer, partition={"part": part})
        try:
            if mode == "append":
                cat.write_table("events", rows, lineage, mode="append")
            else:
                cat.write_table("events", rows, lineage, replace_where={"part": part})
            committed += 1
        except Exception as exc:  # the shared partition's lost race: recorded, the writer goes on
            errors.append(f"{type(exc).__name__}: {exc}")
    Path(report).write_text(json.dumps({"committed": committed, "errors": errors}))


def _race(root: str, spec_file: Path, tmp_path: Path, mode: str, n: int, env: dict) -> list[dict]:
    ctx = multiprocessing.get_context("spawn")
    start = ctx.Event()
    reports = [tmp_path / f"{w}.json" for w in ("a", "b")]
    procs = [ctx.Process(target=_writer, args=(root, str(spec_file), w, n, mode, start, env, str(r)))
             for w, r in zip(("a", "b"), reports)]
    for p in procs:
        p.start()
    start.set()
    for p in procs:
        p.join(180)
    assert [p.exitcode for p in procs] == [0, 0]
    return [json.loads(r.read_text()) for r in reports]


@pytest.mark.parametrize("mode", ["append", "own-partition"])
def test_writers_committing_to_one_table_at_once_all_land(s3, tmp_path, mode):
    """Two processes commit 5 times each to one table on S3 at the same moments: every commit gets its own version
    and no row is lost. delta-rs writes a commit file only if absent (S3's conditional put, which moto enforces);
    the loser of a race re-reads the log, finds no logical conflict (appends; replacements of other partitions)
    and commits at the next version."""
    spec_file = tmp_path / "catalog.yaml"
    spec_file.write_text(yaml.safe_dump(SPEC))
    root = f"s3://clap/writers-{mode}"
    reports = _race(root, spec_file, tmp_path, mode, 5, s3)
    assert [r["errors"] for r in reports] == [[], []] and [r["committed"] for r in reports] == [5, 5]
    cat = Catalog(root, spec=CatalogSpec.load(spec_file))
    history = cat.history("events")
    assert sorted(r.version for r in history) == list(range(10))  # ten commits, ten versions
    rows = cat.read_table("events").to_pandas()
    if mode == "append":
        assert len(rows) == 30 and rows.groupby("writer").i.nunique().to_dict() == {"a": 5, "b": 5}
    else:  # each writer's partition holds its last commit, whole
        assert rows.groupby("writer").i.agg(["min", "max", "count"]).to_dict("index") == {
            "a": {"min": 4, "max": 4, "count": 3}, "b": {"min": 4, "max": 4, "count": 3}}


def test_two_replacements_of_one_partition_never_mix(s3, tmp_path):
    """Both writers replace the same partition: whichever commits last wins, whole; a commit that raced and lost
    is refused by Delta's conflict check rather than merged, and the writer sees the error. Never a mix."""
    spec_file = tmp_path / "catalog.yaml"
    spec_file.write_text(yaml.safe_dump(SPEC))
    root = "s3://clap/writers-shared"
    reports = _race(root, spec_file, tmp_path, "shared", 3, s3)
    cat = Catalog(root, spec=CatalogSpec.load(spec_file))
    rows = cat.read_table("events").to_pandas()
    assert len(rows) == 3 and rows.writer.nunique() == 1 and rows.i.nunique() == 1
    versions = sorted(r.version for r in cat.history("events"))
    assert versions == list(range(sum(r["committed"] for r in reports)))  # every commit that returned is there
    for error in (e for r in reports for e in r["errors"]):  # a loser is told of the conflict, nothing else
        assert any(w in error.lower() for w in ("conflict", "concurrent", "commitfailed")), error
    print(f"shared-partition race: {[r['committed'] for r in reports]} commits, "
          f"{sum(len(r['errors']) for r in reports)} refused")  # a figure, never an assertion
