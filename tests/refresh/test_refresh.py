"""The refresh (flows/refresh.py): its config, checked key by key; one run over every stage on the tiny world; a
refresh with nothing new and with one new log, counted in task runs; and a labeling outage, failed with the stage
named, then rerun so that only labeling and what follows it executes."""

from __future__ import annotations

import re
import time
from pathlib import Path

import pandas.testing
import pytest
import yaml
from typer.testing import CliRunner

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.methods.registry import PRODUCT_METHOD
from clap.navsim.view import link_logs
from clap.refresh.config import STAGES, as_parameters, load, parse
from clap.refresh.template import world_config, write_world_config

SPLITS = ("pretrain", "trainval", "test")


def _app():
    from clap_cli.main import app

    return app


def _deep_update(base: dict, changes: dict) -> dict:
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            _deep_update(base[key], value)
        else:
            base[key] = value
    return base


def write_config(folder: Path, world: Path, changes: dict | None = None, logs: Path | None = None,
                 name: str = "refresh.yaml") -> Path:
    """``clap refresh init``'s config for ``world`` (quick budgets), with ``changes`` applied key by key."""
    out = folder / name
    values = yaml.safe_load(world_config(world, out, quick=True, logs=logs))
    out.write_text(yaml.safe_dump(_deep_update(values, changes or {})))
    return out


# ------------------------------------------------------------------ the config, fast
def test_init_writes_a_config_that_loads_with_paths_beside_it(tiny_world, tmp_path):
    path = write_world_config(tiny_world, tmp_path / "ops" / "refresh.yaml")
    cfg = load(path)
    assert cfg.catalog == str((tmp_path / "ops" / "catalog").resolve())
    assert cfg.sources.navsim_root == str(tiny_world.resolve()) and cfg.stages == STAGES
    assert cfg.partition.oracle.endswith("oracle/labels.parquet") and cfg.schedule.cron == "0 3 * * *"
    assert "../" in path.read_text()  # written relative to the file: the pair moves together
    assert parse(as_parameters(cfg)) == cfg  # a deployment's stored parameters read back to the same config
    result = CliRunner().invoke(_app(), ["refresh", "init", "--world", str(tiny_world), "--out", str(path)])
    assert result.exit_code == 1 and "exists; pass --force" in result.output
    with pytest.raises(ClapError, match="is not a synthetic world"):
        world_config(tmp_path, tmp_path / "x.yaml")
    # promotion takes the product's method, or the first trained one of a list without it
    assert yaml.safe_load(path.read_text())["promotion"]["method"] == PRODUCT_METHOD
    short = yaml.safe_load(world_config(tiny_world, tmp_path / "y.yaml", methods=("frozen", "clap", "lora")))
    assert short["promotion"]["method"] == "clap"


def test_a_record_stored_as_a_flow_parameter_reads_back_as_the_same_config(tiny_world, tmp_path):
    """A flow run's stored parameters hold the record's every field, the ones it makes itself (each split's
    IngestSettings, the labeler spec) included: `clap rerun` reads them back, where a file with such a key is refused."""
    import dataclasses
    import json

    from clap.refresh.config import parse_stored

    cfg = load(write_world_config(tiny_world, tmp_path / "refresh.yaml", quick=True))
    stored = json.loads(json.dumps(dataclasses.asdict(cfg)))
    assert "ingest" in stored and "spec" in stored["labeling"]
    assert parse_stored(stored) == cfg == parse_stored(as_parameters(cfg))
    with pytest.raises(ClapError, match="unknown key 'ingest'"):
        parse(stored)


@pytest.mark.parametrize("changes, message", [
    ({"prompts": {"seeds": "two"}}, "prompts.seeds: expected an integer, got 'two'"),
    ({"prompts": {"methods": ["clap", "clap_agu"]}}, "prompts.methods: unknown method 'clap_agu'"),
    ({"promotion": {"methd": "clap"}}, "unknown key 'promotion.methd'; did you mean 'promotion.method'?"),
    ({"labeling": {"labeler": "gpt"}}, "labeling.labeler: expected one of 'kinematic', 'claude', got 'gpt'"),
    ({"labeling": {"settings": {"max_retries": "4"}}}, "labeling.settings.max_retries: expected an integer"),
    ({"until": "evaluate"}, "until: expected one of 'ingest', 'planner'"),
    ({"augment": {"settings": {"conditions": ["snow"]}}}, r"augment.settings: conditions \['snow'\]: expected"),
    ({"augment": None}, "prompts.methods: clap_aug trains on rain, dusk edits"),
    ({"augment": {"editor": {"kind": "qwen"}}}, "augment.editor: the qwen editor needs"),
    ({"prompts": {"settings": {"mm": 3}}}, "unknown key 'prompts.settings.mm'; did you mean 'prompts.settings.m'?"),
    ({"prompts": {"eval_views": ["fog/world"]}}, r"prompts.eval_views\[0\]: 'fog/world': expected clear or"),
    ({"sources": {"navsim_root": "nowhere"}}, "sources.navsim_root: .*nowhere is not a folder"),
    ({"sources": {"inbox": "no-inbox"}}, "sources.inbox: .*no-inbox is not a folder"),
    ({"sources": {"inbox": "s3://fleet/inbox"}}, "sources.inbox: s3://fleet/inbox: expected a local folder"),
    ({"promotion": {"method": "frozen"}}, "promotion.method: expected one of the prompt methods trained"),
    ({"schedule": {"cron": "every day"}}, "schedule.cron: expected five fields"),
    ({"partition": {"train_on": "claude"}}, "partition.train_on: expected oracle or the labeler"),
    ({"runner": {"kind": "spark"}}, "runner.kind: expected one of 'local', 'dask', 'ray', got 'spark'"),
    ({"runner": {"kind": "ray"}}, r"runner.address: a ray runner needs its cluster's address \(auto, or ray://"),
    ({"runner": {"kind": "local", "gpu_stages": ["augment"]}}, "gpu_stages are for a cluster"),
])
def test_every_bad_key_is_named(tiny_world, tmp_path, changes, message):
    path = write_config(tmp_path, tiny_world, changes)
    with pytest.raises(ClapError, match=message) as info:
        load(path)
    assert str(path) in str(info.value)


def test_an_inbox_that_is_the_sources_folder_is_refused(tiny_world, tmp_path):
    path = write_config(tmp_path, tiny_world, {"sources": {"inbox": str(tiny_world)}})
    with pytest.raises(ClapError, match="sources.inbox: .* is sources.navsim_root itself"):
        load(path)


def test_the_runner_flags_are_checked_before_any_work(tiny_world, tmp_path):
    config = write_config(tmp_path, tiny_world)
    cases = [(["--runner", "ray"], "--runner/--address: runner.address: a ray runner needs its cluster's address"),
             (["--runner", "spark"], "--runner 'spark': expected local, dask or ray")]
    for flags, message in cases:
        result = CliRunner().invoke(_app(), ["refresh", "--config", str(config), *flags])
        assert result.exit_code == 1 and message in " ".join(result.output.split()), result.output
    assert not (tmp_path / "catalog").exists()
    served = CliRunner().invoke(_app(), ["serve", "--config", str(config), "--pool", "p", "--limit", "2"])
    assert served.exit_code == 1 and "--limit is for the serving process" in " ".join(served.output.split())


def test_a_missing_file_and_bad_yaml_are_one_line(tmp_path):
    with pytest.raises(ClapError, match="no such config file"):
        load(tmp_path / "refresh.yaml")
    (tmp_path / "refresh.yaml").write_text("catalog: [unclosed\n")
    with pytest.raises(ClapError, match="not valid YAML"):
        load(tmp_path / "refresh.yaml")
    result = CliRunner().invoke(_app(), ["refresh"])
    assert result.exit_code == 1 and "needs --config FILE" in result.output


def test_a_view_links_logs_and_delivers_the_held_back_one_later(tiny_world, tmp_path):
    every = sorted(p.stem for p in (tiny_world / "navsim_logs" / "trainval").glob("*.pkl"))
    held_back = every[-1]
    view = link_logs(tiny_world, tmp_path / "view", SPLITS, exclude=(held_back,))
    logs = sorted(p.stem for p in (view / "navsim_logs" / "trainval").glob("*.pkl"))
    assert logs == every[:-1]
    assert (view / "sensor_blobs" / "trainval" / logs[0]).is_symlink()
    link_logs(tiny_world, view, SPLITS)
    assert sorted(p.stem for p in (view / "navsim_logs" / "trainval").glob("*.pkl")) == every


# ------------------------------------------------------------------ the flow, slow
def _run_id(output: str) -> str:
    match = re.search(r"^run ([0-9a-f-]{36})$", output, re.M)
    assert match, output
    return match.group(1)


def _tasks(run_id: str) -> dict[str, dict[str, int]]:
    """flow -> state -> task runs under ``run_id``."""
    from orchestration.task_runs import flow_run_tasks

    out: dict[str, dict[str, int]] = {}
    for t in flow_run_tasks(run_id):
        out.setdefault(t.flow, {}).setdefault(t.state, 0)
        out[t.flow][t.state] += 1
    return out


def _work(run_id: str, pattern: str) -> dict[str, str]:
    """Task run name -> state, for the task runs whose name matches ``pattern`` (the work tasks: logs, jobs)."""
    from orchestration.task_runs import flow_run_tasks

    return {t.name: t.state for t in flow_run_tasks(run_id) if re.fullmatch(pattern, t.name)}


@pytest.fixture(scope="module")
def staged(tiny_world, tmp_path_factory, prefect_harness):
    """benchmarks/refresh_incremental.py on the tiny world: a refresh over every log but one trainval log, again
    with nothing new, and again once that log is delivered."""
    from benchmarks.refresh_incremental import measure

    root = tmp_path_factory.mktemp("refresh")
    doc = measure(tiny_world, root, quick=True, methods="frozen,clap", conditions="rain")
    return root, root / "logs", root / "refresh.yaml", doc


def test_a_refresh_runs_every_stage_then_recomputes_only_what_one_new_log_touches(staged):
    root, view, config, doc = staged
    runs = doc["runs"]
    first = runs["from scratch"]
    assert [s["stage"] for s in first["stages"]] == list(STAGES)
    assert first["work"].get("Completed", 0) > 0 and "Cached" not in first["work"], first["work"]
    assert (root / "report" / "report.md").is_file() and first["versions"]["prompt_registry"] is not None
    # each stage's summary is a table artifact on the run, and the report a link artifact
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter

    with get_client(sync_client=True) as client:
        artifacts = client.read_artifacts(artifact_filter=ArtifactFilter(flow_run_id={"any_": [first["run"]]}))
    by_key = {a.key: a for a in artifacts}
    assert {f"refresh-{stage}" for stage in STAGES} | {"refresh-report-link"} <= set(by_key), sorted(by_key)
    # Prefect stores a link artifact as Markdown: [text](link)
    assert by_key["refresh-ingest"].type == "table" and by_key["refresh-report-link"].type == "markdown"
    assert "report.md" in by_key["refresh-report-link"].data

    # nothing new: every log, the planner, every edit and prompt job come from the cache, nothing is committed
    noop = runs["nothing new"]
    assert set(noop["work"]) == {"Cached"}, noop["work"]
    assert noop["versions"] == first["versions"]

    # one new trainval log: its roadblocks' edits and prompt jobs run again, every other one is read from the cache
    held_back = doc["held_back"]
    run = runs["one new log"]["run"]
    logs = _work(run, r"ingest-.*")
    assert logs[f"ingest-{held_back}"] == "Completed"
    assert all(s == "Cached" for name, s in logs.items() if name != f"ingest-{held_back}"), logs
    after = Catalog(root / "catalog").read_table("samples").to_pandas()
    touched = set(after[(after.log_name == held_back) & after.roadblock_id.notna()].roadblock_id)
    jobs = {n.split("-", 1)[1].rsplit("-seed", 1)[0]: s for n, s in _work(run, r"clap-.*-seed0").items()}
    trained = {rb for rb, s in jobs.items() if s == "Completed"}
    kept = {rb for rb, s in jobs.items() if s == "Cached"}
    assert trained == touched & set(jobs) and trained and kept == set(jobs) - touched and kept, (touched, jobs)
    edits = {n.removeprefix("augment-trainval-"): s for n, s in _work(run, r"augment-trainval-.*").items()}
    assert {rb for rb, s in edits.items() if s == "Completed"} == touched & set(edits), (touched, edits)
    assert {rb for rb, s in edits.items() if s == "Cached"} == set(edits) - touched, (touched, edits)
    assert runs["one new log"]["versions"]["samples"] > noop["versions"]["samples"]


@pytest.mark.usefixtures("prefect_harness")
def test_a_labeling_outage_fails_the_refresh_at_its_stage_and_the_rerun_redoes_only_labeling_and_after(
        tiny_world, tmp_path, monkeypatch):
    from tests.fakes.messages_api import FakeMessagesAPI, status
    from tests.fakes.messages_server import serve

    outage = {"on": True}
    api = FakeMessagesAPI(lambda body: status(529) if outage["on"] else {"segments": []})
    config = write_config(tmp_path, tiny_world, {
        "labeling": {"labeler": "claude", "settings": {"max_retries": 0, "requests_per_minute": 6000.0}},
        "augment": None, "prompts": {"methods": ["frozen", "clap"]}, "until": "train"})
    runner = CliRunner()
    with serve(api) as url:
        monkeypatch.setenv("ANTHROPIC_BASE_URL", url)
        monkeypatch.setenv("ANTHROPIC_API_KEY", "test-key")
        failed = runner.invoke(_app(), ["refresh", "--config", str(config)])
        assert failed.exit_code == 1, failed.output
        reason = " ".join(failed.output.split())
        assert "refresh stopped at stage label:" in reason and "failed after the SDK's retries" in reason, reason
        run_id = re.search(r"clap rerun ([0-9a-f-]{36})", reason).group(1)
        sent = len(api.message_requests)
        assert sent > 0
        cat = Catalog(tmp_path / "catalog")
        assert cat.version("prompts") is None  # nothing downstream of labeling ran

        outage["on"] = False
        rerun = runner.invoke(_app(), ["rerun", run_id])
    assert rerun.exit_code == 0, rerun.output
    tasks = _tasks(_run_id(rerun.output))
    # the work before labeling is read from the cache: not one log is ingested or planner pretrained again
    assert set(tasks["ingest"]) <= {"Cached", "Completed"}
    assert set(_work(_run_id(rerun.output), r"ingest-.*").values()) == {"Cached"}
    assert tasks["planner-pretrain"] == {"Cached": 1} and tasks["planner-predict"] == {"Cached": 3}
    # labeling and everything after it executes
    assert tasks["label"].get("Completed", 0) >= 2 and "Cached" not in tasks["label"]
    assert tasks["partition"] == {"Completed": 1}
    assert set(_work(_run_id(rerun.output), r"(frozen|clap)-.*").values()) == {"Completed"}
    assert len(api.message_requests) > sent and Catalog(tmp_path / "catalog").version("prompts") is not None
    refused = runner.invoke(_app(), ["rerun", _run_id(rerun.output)])
    assert refused.exit_code == 1 and "not failed; pass --force" in refused.output


@pytest.mark.faults  # two Dask clusters and three refreshes: minutes
@pytest.mark.usefixtures("prefect_harness")
def test_on_a_dask_cluster_ingestion_edits_and_prompts_equal_the_local_run_and_nothing_new_executes_nothing(
        staged, tmp_path, monkeypatch):
    """The same refresh as the local one above (every log delivered by now), on a real scheduler and two worker
    processes: the tables equal the local catalog's, which got there incrementally; the augment stage's tasks all
    ran on the worker that declares a GPU. Then the refresh again, from another flow process on a cluster of new
    workers: not one work task executes, because every result is read from the catalog, not from a home."""
    from distributed import Client, get_task_stream
    from prefect.settings import PREFECT_API_URL, PREFECT_RESULTS_LOCAL_STORAGE_PATH, temporary_settings

    from benchmarks.refresh_incremental import TABLES, _counts
    from tests.fixtures.dask_cluster import local_cluster

    root, view, config, _ = staged
    values = as_parameters(load(config))  # absolute paths: the copy lives elsewhere
    values.update(catalog=str(tmp_path / "catalog"), report=str(tmp_path / "report"),
                  runner={"kind": "dask", "address": "tcp://127.0.0.1:1", "gpu_stages": ["augment"]})
    remote = tmp_path / "refresh.yaml"
    remote.write_text(yaml.safe_dump(values))
    # Prefect's default result path, ~/.prefect/storage: the flow process's store travels to the workers with the
    # run's context, so on one machine an absolute path would be one shared folder; under ~ it is each process's
    # own, as it is each machine's own disk on a real cluster
    homes = {name: tmp_path / "homes" / name for name in ("flow-a", "flow-b", "cluster-a", "cluster-b")}
    monkeypatch.setenv("HOME", str(homes["flow-a"]))
    with temporary_settings({PREFECT_RESULTS_LOCAL_STORAGE_PATH: "~/.prefect/storage"}):
        with local_cluster(PREFECT_API_URL.value(), homes["cluster-a"]) as address, Client(address) as client:
            with get_task_stream(client) as stream:
                result = CliRunner().invoke(_app(), ["refresh", "--config", str(remote), "--address", address])
            assert result.exit_code == 0, result.output
            workers = {a: w["name"] for a, w in client.scheduler_info()["workers"].items()}
        versions = {t: Catalog(tmp_path / "catalog").version(t) for t in TABLES}
        monkeypatch.setenv("HOME", str(homes["flow-b"]))
        with local_cluster(PREFECT_API_URL.value(), homes["cluster-b"]) as address:
            t0 = time.perf_counter()
            again = CliRunner().invoke(_app(), ["refresh", "--config", str(remote), "--address", address])
            print(f"nothing new, new workers: {time.perf_counter() - t0:.1f} s")  # a figure, never an assertion
        assert again.exit_code == 0, again.output
    ran = [(t["key"], workers.get(t["worker"])) for t in stream.data]
    edits = [name for key, name in ran if "augment_roadblock" in str(key)]
    assert edits and set(edits) == {"gpu"}, ran
    assert {name for key, name in ran if "ingest_log" in str(key)} <= {"cpu", "gpu"}
    assert any("train_and_evaluate" in str(key) for key, _ in ran) and any("ingest_log" in str(k) for k, _ in ran)

    # nothing new: every log, the planner, its predictions, every edit and prompt job is Cached, though no process
    # of the second refresh ever ran one of them; the records are the catalog's, none is left in a home
    from orchestration.task_runs import flow_run_tasks

    work = _counts(_run_id(again.output))["work"]
    executed = [(t.flow, t.name) for t in flow_run_tasks(_run_id(again.output)) if t.state == "Completed"]
    assert set(work) == {"Cached"} and work["Cached"] >= len(edits), (work, executed)
    assert len(list((tmp_path / "catalog" / "_results").iterdir())) >= work["Cached"]
    left = [p for home in homes.values() for p in (home / ".prefect" / "storage").rglob("*") if p.is_file()]
    assert not left, left
    assert {t: Catalog(tmp_path / "catalog").version(t) for t in TABLES} == versions  # and nothing is committed

    local, dask = Catalog(root / "catalog"), Catalog(tmp_path / "catalog")
    for table, keys in (("samples", ["token"]), ("augmented_frames", ["token", "condition", "attempt"]),
                        ("evaluation", ["method", "roadblock_id", "subset", "seed", "view"])):
        a = local.read_table(table).to_pandas().sort_values(keys).reset_index(drop=True)
        b = dask.read_table(table).to_pandas().sort_values(keys).reset_index(drop=True)
        # where and how long: paths under each catalog, the partition version each got there by, and timings
        drop = [c for c in a.columns if c in ("partition_version", "prompts_path", "sensor_root")
                or c.endswith("_seconds")]
        assert len(a) == len(b) > 0, table
        pandas.testing.assert_frame_equal(a.drop(columns=drop), b.drop(columns=drop), check_exact=table != "evaluation",
                                        rtol=1e-9)


def test_the_v2x_loop_a_vehicle_uploads_a_log_the_refresh_learns_from_it_and_the_next_fetch_shows_the_decision(
        staged, tmp_path):
    """The paper's loop over loopback HTTP, after the refreshes above (a real uvicorn server, the real client, a
    real refresh and promotion): a vehicle uploads a new traversal of one long-tail roadblock into the service's
    inbox; `clap refresh` with `sources.inbox` ingests it beside the sources, retrains that roadblock's jobs alone
    and decides its promotion; the vehicle's next fetch sees a new ETag where the pair was promoted, the same answer
    where it was kept, and every other roadblock's answer unchanged. Placed last: it adds a log to the catalog that
    the tests above read."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from clap.navsim.roadblocks import make_strategy
    from clap.promote.registry import read_rows
    from clap.sim.world import ORACLE_SCHEMA, LogPlan, build_world, generate_log, plan_logs
    from clap.v2x.client import V2XClient
    from clap.v2x.pack import pack_log
    from clap.v2x.service import build_app
    from clap.v2x.tokens import TokenStore
    from tests.fixtures.tiny_world import SEED, TINY
    from tests.fixtures.v2x_server import serving

    root, view, config, doc = staged
    world = Path(doc["world"])
    cat = Catalog(root / "catalog")
    backbone = read_rows(cat).backbone_hash.iloc[-1]
    # a drive of the tiny_world fixture's world (its preset and seed)
    first = next(p for p in plan_logs(TINY, SEED, build_world(TINY, SEED)) if p.split == "trainval")
    new = LogPlan("trainval", 900, first.road, first.first, first.last)  # an index the world never drew: a new drive
    oracle = generate_log(TINY, SEED, new, str(tmp_path / "car"))
    roadblock = next(r["roadblock_id"] for r in oracle if r["scenario"] != "ordinary")
    # the labels a labeler would give the upload: the world's oracle, which the simulation that drove it knows
    labels = pa.concat_tables([pq.read_table(world / "oracle" / "labels.parquet"),
                               pa.Table.from_pylist(oracle, schema=ORACLE_SCHEMA)])
    pq.write_table(labels, root / "oracle-v2x.parquet")
    values = yaml.safe_load(config.read_text())
    inbox = root / "inbox"
    inbox.mkdir()
    values["sources"]["inbox"] = "inbox"
    values["partition"]["oracle"] = "oracle-v2x.parquet"
    loop_config = root / "refresh-v2x.yaml"
    loop_config.write_text(yaml.safe_dump(values))

    store = TokenStore(tmp_path / "tokens.json")
    _, token = store.create("car-7", ["prompts:read", "traces:write"])
    app = build_app(cat, make_strategy("geofence", world / "maps" / "roadblocks.geojson"), store, inbox=inbox)
    trained = sorted(set(cat.read_table("prompt_registry").to_pandas().roadblock_id))
    assert roadblock in trained
    answer = lambda out: out.pair.etag if out.pair else out.reason  # noqa: E731
    with serving(app) as url, V2XClient(url, token, backbone, tmp_path / "cache") as car:
        before = {rb: answer(car.fetch(rb)) for rb in trained}
        accepted = car.upload(pack_log(tmp_path / "car", "trainval", new.log_name))
        assert accepted["log_name"] == new.log_name
        decided = len(read_rows(cat, backbone))

        result = CliRunner().invoke(_app(), ["refresh", "--config", str(loop_config)])
        assert result.exit_code == 0, result.output
        run = _run_id(result.output)
        after = {rb: answer(car.fetch(rb)) for rb in trained}

    logs = _work(run, r"ingest-.*")
    assert logs[f"ingest-{new.log_name}"] == "Completed"
    assert all(s == "Cached" for name, s in logs.items() if name != f"ingest-{new.log_name}"), logs
    frames = cat.read_table("frames").to_pandas()
    assert (frames[frames.log_name == new.log_name].sensor_root == str(inbox / "sensor_blobs" / "trainval")).all()
    jobs = {n.split("-", 1)[1].rsplit("-seed", 1)[0]: s for n, s in _work(run, r"clap-.*-seed0").items()}
    assert {rb for rb, s in jobs.items() if s == "Completed"} == {roadblock}, jobs
    assert {rb for rb, s in jobs.items() if s == "Cached"} == set(jobs) - {roadblock}, jobs

    new_rows = read_rows(cat, backbone).iloc[decided:]  # the decisions this refresh made (rows in sequence)
    assert set(new_rows.roadblock_id) == {roadblock}, new_rows[["roadblock_id", "outcome"]]
    outcome = new_rows.outcome.iloc[-1]
    assert outcome in ("promoted", "kept"), new_rows
    if outcome == "promoted":
        assert after[roadblock] != before[roadblock] and after[roadblock].startswith('"'), (before, after)
    else:
        assert after[roadblock] == before[roadblock], (before, after)
    assert {rb: a for rb, a in after.items() if rb != roadblock} == \
        {rb: b for rb, b in before.items() if rb != roadblock}
