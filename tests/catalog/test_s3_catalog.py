"""The catalog on an object store: a moto S3 server on loopback, the catalog at s3://clap/<prefix>. A refresh
ingests, plans, labels and trains prompt jobs there; export and time travel read it back; a rerun finds its cache
there; and writers committing to one table in lockstep race for each version, the loser retried or refused by
Delta's own conflict detection."""

from __future__ import annotations

import json
import multiprocessing
import os
import time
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
from tests.fixtures.s3_server import moto_s3
from tests.refresh.test_refresh import write_config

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
    from clap_cli.main import app

    return app


@pytest.mark.usefixtures("prefect_harness")
def test_a_refresh_writes_its_catalog_to_s3_and_reads_it_back(s3, tiny_world, tmp_path):
    import boto3

    config = write_config(tmp_path, tiny_world, {
        "catalog": "s3://clap/refresh", "report": "report", "augment": None,
        "prompts": {"methods": ["frozen", "clap"]}, "until": "train"})
    runner = CliRunner()
    first = runner.invoke(_app(), ["refresh", "--config", str(config)])
    assert first.exit_code == 0, first.output
    assert not Path("s3:").exists()  # nothing went to a local folder named like the URI

    cat = Catalog("s3://clap/refresh")
    pages = boto3.client("s3").get_paginator("list_objects_v2").paginate(Bucket="clap", Prefix="refresh/")
    keys = [o["Key"] for page in pages for o in page.get("Contents", [])]
    assert "refresh/_clap_catalog_id" in keys
    # the cached tasks' results and cache records live with the catalog, on S3 (tasks/results.py)
    assert any(k.startswith("refresh/_results/ingest-log-") for k in keys)
    assert any(k.startswith("refresh/_results/clap-job-") for k in keys)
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
    with pytest.raises(ClapError, match="augment: edited images are written under <catalog>/augmented/"):
        load(config)
    from clap.augment.stage import local_edit_base

    with pytest.raises(ClapError, match="on an object store"):
        local_edit_base("s3://clap/x")


SPEC = {"version": 1, "datasets": {"events": {
    "kind": "table", "description": "a test table", "producer": "tests", "partition_by": ["part"],
    "columns": [{"name": "part", "type": "string", "nullable": False},
                {"name": "writer", "type": "string", "nullable": False},
                {"name": "i", "type": "int64", "nullable": False}]}}}


def _writer(root: str, spec_file: str, writer: str, n: int, mode: str, barrier, env: dict, report: str) -> None:
    """One process committing ``n`` times; what each commit returned (its version, or the error) goes to ``report``
    (JSON). The two writers meet at ``barrier`` once each has read the table and streamed its rows, before either
    commits: every round, both commits race for the same next version."""
    os.environ.update(env)
    import clap.catalog

    # the catalog's commit point after the rows are streamed (clap.faults) is where a writer waits for the other
    clap.catalog.commit_point = lambda name: barrier.wait(60) if name == "table:events:streamed" else None
    cat = Catalog(root, spec=CatalogSpec.load(spec_file))
    outcomes: list = []
    for i in range(n):
        part = writer if mode == "own-partition" else "shared"
        rows = pa.table({"part": [part] * 3, "writer": [writer] * 3, "i": [i] * 3})
        lineage = Lineage(producer="tests", code_version="1", config_hash=writer, partition={"part": part},
                          extra={"i": i})
        try:
            if mode == "append":
                outcomes.append(cat.write_table("events", rows, lineage, mode="append"))
            else:
                outcomes.append(cat.write_table("events", rows, lineage, replace_where={"part": part}))
        except Exception as exc:  # the shared partition's lost race: recorded, the writer goes on
            outcomes.append(f"{type(exc).__name__}: {exc}")
    Path(report).write_text(json.dumps(outcomes))


def _race(root: str, spec_file: Path, tmp_path: Path, mode: str, n: int, env: dict) -> list[list]:
    """Each writer's outcomes, after an empty first commit (version 0): the table exists before the race."""
    cat = Catalog(root, spec=CatalogSpec.load(spec_file))
    empty = pa.table({"part": pa.array([], pa.string()), "writer": pa.array([], pa.string()),
                      "i": pa.array([], pa.int64())})
    assert cat.write_table("events", empty, Lineage(producer="tests", code_version="1", config_hash="")) == 0
    ctx = multiprocessing.get_context("spawn")
    barrier = ctx.Barrier(2)
    reports = [tmp_path / f"{w}.json" for w in ("a", "b")]
    procs = [ctx.Process(target=_writer, args=(root, str(spec_file), w, n, mode, barrier, env, str(r)))
             for w, r in zip(("a", "b"), reports)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(180)
    assert [p.exitcode for p in procs] == [0, 0]
    return [json.loads(r.read_text()) for r in reports]


@pytest.mark.faults  # races: writers in lockstep through moto's server
@pytest.mark.parametrize("mode", ["append", "own-partition"])
def test_writers_committing_to_one_table_in_lockstep_all_land_and_a_lost_race_is_retried(s3, tmp_path, mode):
    """Two processes commit 4 times each to one table on S3, in lockstep: each round both read version V and both
    commit. delta-rs writes a commit file only if absent (S3's conditional put, which moto enforces); the loser of
    a round finds V+1 taken, re-reads the log, finds no logical conflict (appends; replacements of other
    partitions) and commits at V+2, recording the retry. Every commit lands, at the version it was told."""
    n = 4
    spec_file = tmp_path / "catalog.yaml"
    spec_file.write_text(yaml.safe_dump(SPEC))
    root = f"s3://clap/writers-{mode}"
    reports = _race(root, spec_file, tmp_path, mode, n, s3)
    assert all(isinstance(v, int) for r in reports for v in r), reports  # no writer met an error
    assert sorted(v for r in reports for v in r) == list(range(1, 2 * n + 1)), reports  # each its own version
    cat = Catalog(root, spec=CatalogSpec.load(spec_file))
    history = cat.history("events")
    assert sorted(r.version for r in history) == list(range(2 * n + 1))
    # each round's two commits try V+1 at once: the loser's put finds it taken, and delta-rs checks it against the
    # winner and retries at V+2, counting the retry. (Now and then the winner's data files take long enough that
    # the two tries do not overlap and the round counts none; a race that never happened counts none at all.)
    retried = [r.version for r in history if r.retries]
    assert retried, [(r.version, r.retries) for r in history]
    print(f"{mode} race: {len(retried)} of {n} rounds retried")  # a figure, never an assertion
    rows = cat.read_table("events").to_pandas()
    if mode == "append":
        assert len(rows) == 6 * n and rows.groupby("writer").i.nunique().to_dict() == {"a": n, "b": n}
    else:  # each writer's partition holds its last commit, whole
        assert rows.groupby("writer").i.agg(["min", "max", "count"]).to_dict("index") == {
            "a": {"min": n - 1, "max": n - 1, "count": 3}, "b": {"min": n - 1, "max": n - 1, "count": 3}}


@pytest.mark.faults  # a race
def test_two_replacements_of_one_partition_in_lockstep_one_lands_the_other_is_refused(s3, tmp_path):
    """Both writers replace the same partition, in lockstep: each round exactly one commit lands and the other is
    refused by Delta's conflict check (the rows it replaced changed under it), never merged; the partition holds
    the last landed commit's rows, whole."""
    n = 3
    spec_file = tmp_path / "catalog.yaml"
    spec_file.write_text(yaml.safe_dump(SPEC))
    root = "s3://clap/writers-shared"
    reports = _race(root, spec_file, tmp_path, "shared", n, s3)
    landed = sorted(v for r in reports for v in r if isinstance(v, int))
    refused = [e for r in reports for e in r if not isinstance(e, int)]
    assert landed == list(range(1, n + 1)) and len(refused) == n, reports  # one of each per round
    for round_ in range(n):
        assert sum(isinstance(r[round_], int) for r in reports) == 1, reports
    for error in refused:  # a loser is told of the conflict, nothing else
        assert error.startswith("CommitFailedError") and "concurrent" in error.lower(), error
    cat = Catalog(root, spec=CatalogSpec.load(spec_file))
    newest = cat.history("events")[0]
    assert newest.version == n and not newest.retries
    rows = cat.read_table("events").to_pandas()
    assert len(rows) == 3 and set(rows.writer) == {newest.lineage.config_hash}
    assert set(rows.i) == {newest.lineage.extra["i"]} == {n - 1}


def _leaser(root: str, name: str, barrier, env: dict, report: str) -> None:
    """One refresh taking the catalog's lease on S3: the two meet at ``barrier`` once each has streamed its acquire,
    before either commits, so both append an acquire at the same moment. It writes 'held' or the refusal."""
    os.environ.update(env)
    import clap.catalog
    from clap.lease import CatalogHeld, hold

    waited = []

    def meet(point: str) -> None:  # the first acquire only: a retry after a lost first commit goes on alone
        if point == "table:catalog_lease:streamed" and not waited:
            waited.append(point)
            barrier.wait(60)

    clap.catalog.commit_point = meet
    try:
        with hold(Catalog(root), f"refresh run {name}"):
            Path(report).write_text("held")
            clap.catalog.commit_point = lambda point: None  # the other's release is not waited for
            time.sleep(3)  # long enough that the loser, replaying, sees this lease live
    except CatalogHeld as exc:
        Path(report).write_text(str(exc))


@pytest.mark.faults  # two processes racing for the lease
def test_two_refreshes_taking_an_s3_catalogs_lease_at_once_one_holds_it_and_the_other_refuses(s3, tmp_path):
    """The object-store lease (a log of events in catalog_lease, ordered by Delta's conditional-put commits): two
    acquires appended in lockstep both land, and the replay gives the lease to the earlier commit."""
    root = "s3://clap/lease-race"
    ctx = multiprocessing.get_context("spawn")
    barrier = ctx.Barrier(2)
    reports = [tmp_path / f"{w}.txt" for w in ("a", "b")]
    procs = [ctx.Process(target=_leaser, args=(root, w, barrier, s3, str(r))) for w, r in zip(("a", "b"), reports)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(180)
    assert [p.exitcode for p in procs] == [0, 0]
    said = sorted(r.read_text() for r in reports)  # "held" sorts first
    assert said[0] == "held", said
    assert "is held by refresh run" in said[1] and "refuses to start beside it" in said[1], said
    history = Catalog(root).history("catalog_lease")
    events = [r.lineage.extra["lease"]["event"] for r in sorted(history, key=lambda r: r.version)]
    assert events.count("acquire") == 2 and events[-1] == "release"
