"""The partition pipeline under Prefect on the tiny world: labeling (kinematic, and Claude through a fake Messages
API on a loopback socket), the partition from labels, its report, and prompts trained on it; what labeling may
spend, in a batch run and across a refresh's reruns; and `clap label` killed with SIGKILL and run again.

The Claude runs go through the real SDK, built by the flow's own tasks from ANTHROPIC_BASE_URL and
ANTHROPIC_API_KEY, against tests.fakes.messages_server on 127.0.0.1: nothing reaches the network.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pandas as pd
import pytest
import yaml
from typer.testing import CliRunner

from clap.catalog import Catalog
from clap.labeling.labelers import LabelerSpec
from tests.fakes.messages_api import FakeMessagesAPI, OracleAnswerer
from tests.fakes.messages_server import serve
from clap.labeling.routes import read_route_inputs
from clap.labeling.settings import LabelSettings
from clap.labeling.store import current_segments
from clap.labeling.taxonomy import TAXONOMY_FILE
from clap.methods.settings import ClapSettings
from clap.navsim.map_context import read_map_context
from clap.navsim.settings import IngestSettings
from clap.planner.pretrain import PlannerSettings
from clap.planner.train import TrainSettings
from clap.sim.presets import preset

pytestmark = [pytest.mark.usefixtures("prefect_harness"), pytest.mark.slow]
FAST = PlannerSettings(pretrain=TrainSettings(epochs=1), finetune=TrainSettings(epochs=1, hint_rate=0.0))
SPLITS = ("trainval", "test")
UPSTREAM = ("frames", "samples", "routes", "planners", "predictions")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The tiny world, ingested, with a frozen planner's predictions: everything labeling reads."""
    from flows.ingest import ingest_flow
    from flows.planner import predict_flow, pretrain_flow
    from flows.world import world_flow

    root = tmp_path_factory.mktemp("labeling")
    world = world_flow(preset("tiny"), 0, str(root / "world"))
    geofence = str(Path(world) / "maps" / "roadblocks.geojson")
    catalog = str(root / "catalog")
    for split in ("pretrain", *SPLITS):
        ingest_flow(world, IngestSettings(split=split, strategy="geofence", geofence=geofence), catalog,
                    show_progress=False)
    planner = pretrain_flow(catalog, geofence, FAST)
    predict_flow(catalog, planner, ("pretrain", *SPLITS))
    return {"root": root, "world": world, "geofence": geofence, "catalog": catalog, "planner": planner}


def _versions(catalog: str, names=UPSTREAM) -> dict:
    cat = Catalog(catalog)
    return {n: cat.version(n) for n in names}


def _label(world, spec, **kwargs):
    from flows.label import label_flow

    return label_flow(world["catalog"], spec, world["planner"].backbone_hash, SPLITS, world["geofence"],
                      show_progress=False, **kwargs)


def _partition(world, source):
    from flows.partition import partition_flow

    return partition_flow(world["catalog"], source, world["planner"].backbone_hash)


@pytest.fixture(scope="module")
def oracle_api(world):
    """A fake Messages API that answers from the oracle with noise, served on loopback for the whole module."""
    cat = Catalog(world["catalog"])
    routes = read_route_inputs(cat, SPLITS, read_map_context(world["geofence"]))
    labels = pd.read_parquet(Path(world["world"]) / "oracle" / "labels.parquet")
    api = FakeMessagesAPI(OracleAnswerer.from_oracle(labels, routes, seed=0))
    with serve(api) as url:
        yield api, url


@pytest.fixture
def claude_env(oracle_api, monkeypatch):
    api, url = oracle_api
    monkeypatch.setenv("ANTHROPIC_BASE_URL", url)
    monkeypatch.setenv("ANTHROPIC_API_KEY", "test-key")
    return api


def test_kinematic_labels_become_a_partition_with_a_reason_for_every_proposed_frame(world):
    before = _versions(world["catalog"])
    run = _label(world, LabelerSpec("kinematic"))
    plan = run.plan.plan
    assert run.sent == len(plan.send) > 0 and plan.triaged  # triage skips routes no segment could survive
    assert run.dollars == 0.0
    build = _partition(world, "kinematic")
    cat = Catalog(world["catalog"])
    # triage leaves the test split alone: its labels do not pass validation, so all its routes were sent
    split_of = cat.read_table("routes").to_pandas().set_index("route_id").split
    assert set(split_of[list(plan.triaged)]) == {"trainval"} and "test" in set(split_of[list(plan.send)])
    part = cat.read_table("partition").to_pandas()
    kin = part[part.source == "kinematic"]
    samples = cat.read_table("samples").to_pandas()
    routed = samples[samples.split.isin(SPLITS) & samples.route_id.notna()]
    assert set(kin.token) == set(routed.token)  # every routed planner sample of trainval and test, once
    assert kin.is_challenging.sum() == build.counts["challenging"] > 0
    assert kin.fine_label[kin.is_challenging].notna().all() and kin.fine_label[~kin.is_challenging].isna().all()
    segments = cat.read_table("segments").to_pandas()
    assert set(segments.labeler) == {"kinematic"} and (segments.uncertainty == "high").all()
    decisions = cat.read_table("partition_decisions").to_pandas()
    proposed = {t for r in cat.read_table("routes").to_pandas().itertuples() for t in
                r.tokens for s in segments[segments.route_id == r.route_id].itertuples()
                if s.start_frame <= list(r.tokens).index(t) <= s.end_frame}
    assert set(decisions.token) == proposed
    assert set(decisions.token[decisions.step == "kept"]) == set(kin.token[kin.is_challenging])
    assert _versions(world["catalog"]) == before  # labeling writes only its own tables
    for table in ("segments", "label_requests", "partition_decisions"):  # every new table exports
        out = world["root"] / f"{table}.parquet"
        result = CliRunner().invoke(_app(), ["catalog", "export", table, "--out", str(out), "--catalog",
                                             world["catalog"]])
        assert result.exit_code == 0, result.output
        assert len(pd.read_parquet(out)) == cat.read_table(table).num_rows > 0

    # nothing changed: nothing is labelled again and the partition is not rebuilt
    again = _label(world, LabelerSpec("kinematic"))
    assert again.sent == 0 and len(again.plan.plan.cached) == len(plan.send)
    assert not _partition(world, "kinematic").rebuilt


def test_claude_labels_through_the_sdk_and_a_rerun_sends_no_request(world, claude_env):
    api = claude_env
    spec = LabelerSpec("claude", LabelSettings(max_concurrency=2, requests_per_minute=6000))
    run = _label(world, spec)
    n = len(run.plan.plan.send)
    assert run.sent == n > 0 and run.flagged == 0 and len(api.message_requests) == n
    first = api.message_requests[0]
    assert first["tool_choice"] == {"type": "tool", "name": "report_segments"}
    assert first["system"][-1]["cache_control"] == {"type": "ephemeral"}
    assert first["temperature"] == 0.0  # through extra_body
    cat = Catalog(world["catalog"])
    usage = cat.read_table("label_usage").to_pandas()
    usage = usage[usage.labeler == "claude"]
    assert len(usage) == n and usage.dollars.sum() == pytest.approx(run.dollars) and run.dollars > 0
    assert not usage.batch.any()

    again = _label(world, spec)
    assert again.sent == 0 and len(api.message_requests) == n  # cached: no request at all
    # another request shape labels again; going back to the first finds its answers, sends nothing, reads them once
    segments_before = current_segments(Catalog(world["catalog"]), "claude")
    other = _label(world, LabelerSpec("claude", LabelSettings(max_concurrency=2, requests_per_minute=6000,
                                                              image_width=400, image_height=225)))
    assert other.sent == n
    back = _label(world, spec)
    assert back.sent == 0 and len(back.plan.plan.restored) == n and len(api.message_requests) == 2 * n
    after = current_segments(Catalog(world["catalog"]), "claude")
    assert after[["route_id", "start_frame", "end_frame"]].equals(segments_before[["route_id", "start_frame",
                                                                                   "end_frame"]])
    build = _partition(world, "claude")
    assert build.rebuilt and build.counts["challenging"] > 0
    result = CliRunner().invoke(_app(), ["partition", "report", "--catalog", world["catalog"], "--labels", "claude",
                                         "--world", world["world"], "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["source"] == "claude" and report["reference"] == "oracle"
    stages = report["stages"]
    assert list(stages) == ["proposed", "after validation", "after coherence"]
    # the answerer labels from the oracle, so the steps can only trade recall for precision
    assert stages["proposed"]["recall"] >= stages["after validation"]["recall"] >= stages["after coherence"]["recall"]
    assert stages["proposed"]["precision"] > 0.7


def test_a_changed_taxonomy_relabels_and_repartitions_and_nothing_upstream_reruns(world, claude_env, tmp_path):
    api = claude_env
    spec = LabelerSpec("claude", LabelSettings(max_concurrency=2, requests_per_minute=6000))
    _label(world, spec)
    partition_before = _partition(world, "claude").version
    upstream = _versions(world["catalog"])
    sent_before = len(api.message_requests)
    taxonomy = tmp_path / "taxonomy.yaml"
    text = TAXONOMY_FILE.read_text().replace("  none:", '  animal_crossing: "an animal on the road"\n  none:', 1)
    assert "animal_crossing" in text
    taxonomy.write_text(text)
    changed = LabelerSpec("claude", spec.settings, taxonomy_file=str(taxonomy))
    run = _label(world, changed)
    assert run.sent == len(run.plan.plan.send) > 0 and not run.plan.plan.cached
    assert len(api.message_requests) == sent_before + run.sent
    assert "animal_crossing" in json.dumps(api.message_requests[-1]["tools"])
    rebuilt = _partition(world, "claude")
    assert rebuilt.rebuilt and rebuilt.version > partition_before
    # and the stages upstream of labeling, run again, find nothing to do: the taxonomy is not in their keys
    from flows.ingest import ingest_flow
    from flows.planner import predict_flow

    ingest = ingest_flow(world["world"], IngestSettings(split="trainval", strategy="geofence",
                                                        geofence=world["geofence"]), world["catalog"],
                         show_progress=False)
    predict_flow(world["catalog"], world["planner"], SPLITS)
    assert ingest.cached == ingest.commit.n_logs and _versions(world["catalog"]) == upstream


def test_the_budget_stops_submitting_and_a_rerun_goes_on_where_it_stopped(world, claude_env):
    api = claude_env
    spec = LabelerSpec("claude", LabelSettings(max_concurrency=1, requests_per_minute=6000, image_width=320,
                                               image_height=180))  # another request shape: nothing is cached
    sent_before = len(api.message_requests)
    budget = 0.05
    stopped = _label(world, spec, budget_usd=budget, chunk_routes=1)  # one route per chunk: the budget carries over
    per_request = stopped.dollars / stopped.sent
    assert 2 <= stopped.sent < len(stopped.plan.plan.send) and stopped.budget_stopped > 0
    assert budget <= stopped.dollars <= budget + per_request  # stops at the first chunk after the budget is spent
    assert stopped.sent + stopped.budget_stopped == len(stopped.plan.plan.send)
    rest = _label(world, spec)
    assert rest.sent == stopped.budget_stopped and len(rest.plan.plan.cached) == stopped.sent
    assert len(api.message_requests) == sent_before + stopped.sent + rest.sent
    usage = Catalog(world["catalog"]).read_table("label_usage").to_pandas()
    keys = set(stopped.plan.plan.keys.values())
    assert len(usage[usage.request_key.isin(keys)]) == stopped.sent + rest.sent  # every paid answer, once


def test_batch_mode_records_its_batches_and_labels_every_route(world, claude_env):
    api = claude_env
    spec = LabelerSpec("claude", LabelSettings(mode="batch", batch_poll_s=0.01, image_width=480, image_height=270))
    creates = len(api.batch_creates)
    run = _label(world, spec)
    assert run.sent == len(run.plan.plan.send) > 0 and len(api.batch_creates) > creates
    cat = Catalog(world["catalog"])
    batches = cat.read_table("label_batches").to_pandas()
    assert set(batches.state) == {"intent", "submitted", "collected"}
    assert set(batches.batch_id[batches.state == "submitted"]) == set(batches.batch_id[batches.state == "collected"])
    # each batch's intent was recorded before its create, and its id resolves it
    assert set(batches.intent_id[batches.state == "intent"]) == set(batches.intent_id[batches.state == "submitted"])
    usage = cat.read_table("label_usage").to_pandas()
    assert usage[usage.request_key.isin(set(run.plan.plan.keys.values()))].batch.all()


def _app():
    from clap_cli.main import app

    return app


def test_prompts_train_on_a_labeler_partition_and_evaluate_on_the_oracles_labels(world):
    from flows.train import clap_flow

    _label(world, LabelerSpec("kinematic"))
    version = _partition(world, "kinematic").version
    oracle = str(Path(world["world"]) / "oracle" / "labels.parquet")
    run = clap_flow(world["catalog"], world["planner"], oracle, world["geofence"], ("frozen", "clap"), (0,),
                    ClapSettings(m=4, n=4, stage1_epochs=2, stage2_epochs=2), labels="kinematic",
                    eval_labels="oracle", label_partition_version=version, show_progress=False)
    assert run.trained > 0
    cat = Catalog(world["catalog"])
    ev = cat.read_table("evaluation").to_pandas()
    mine = ev[ev.partition_source == "kinematic"]
    assert set(mine.eval_partition_source) == {"oracle"} and set(mine.method) == {"frozen", "clap"}
    prompts = cat.read_table("prompts").to_pandas()
    assert set(prompts.partition_source) == {"kinematic"}
    # hard rows count the oracle's challenging test frames, whatever the prompts trained on
    part = cat.read_table("partition").to_pandas()
    test = part[(part.source == "oracle") & (part.split == "test")]
    hard = mine[(mine.method == "frozen") & (mine.subset == "hard")].set_index("roadblock_id").n_frames
    assert hard.to_dict() == test[test.is_challenging & test.roadblock_id.isin(hard.index)].groupby(
        "roadblock_id").size().to_dict()
    result = CliRunner().invoke(_app(), ["evaluate", "--catalog", world["catalog"], "--partition", "kinematic",
                                         "--eval-partition", "oracle", "--json"])
    assert result.exit_code == 0, result.output
    assert set(json.loads(result.output)["methods"]) == {"frozen", "clap"}


def test_the_dry_run_prints_dollars_and_sends_nothing(world, claude_env):
    api = claude_env
    sent = len(api.requests)
    result = CliRunner().invoke(_app(), ["label", "--catalog", world["catalog"], "--labeler", "claude", "--mode",
                                         "batch", "--image-size", "640x360", "--dry-run", "--map",
                                         world["geofence"]])
    assert result.exit_code == 0, result.output
    assert "dry run: nothing was sent" in result.output and "$" in result.output
    assert "triage saves" in result.output
    assert len(api.requests) == sent


# -- what labeling may spend --------------------------------------------------------------------------------------

def _usage_as_estimated(world, spec, output_tokens: int):
    """An answer_fn answering no segment, whose usage is the dry run's estimate of the route's input (the prefix
    written once, then read) with ``output_tokens``."""
    from clap.labeling.labelers import load_instructions
    from tests.fakes.messages_api import answer, route_id_of
    from clap.labeling.plan import estimate_request

    routes = {r.route_id: r for r in read_route_inputs(Catalog(world["catalog"]), SPLITS,
                                                      read_map_context(world["geofence"]))}
    prompt, written = load_instructions(spec), []

    def answer_fn(body):
        e = estimate_request(routes[route_id_of(body)[0]], prompt, spec.settings)
        write = not written
        written.append(True)
        return answer([], usage={"input_tokens": e.route_tokens, "output_tokens": output_tokens,
                                 "cache_creation_input_tokens": e.prefix_tokens if write else 0,
                                 "cache_read_input_tokens": 0 if write else e.prefix_tokens})

    return answer_fn


def test_a_batch_run_spends_within_its_budget_and_label_usage_holds_the_real_spend(world, monkeypatch):
    spec = LabelerSpec("claude", LabelSettings(mode="batch", batch_poll_s=0.01, image_width=352, image_height=198))
    # answers shorter than any estimate: the spend is below the reservations, and it is what is recorded
    api = FakeMessagesAPI(_usage_as_estimated(world, spec, output_tokens=60))
    with serve(api) as url:
        monkeypatch.setenv("ANTHROPIC_BASE_URL", url)
        monkeypatch.setenv("ANTHROPIC_API_KEY", "test-key")
        from tasks.labeling import plan_labeling

        estimate = plan_labeling.fn(world["catalog"], spec, SPLITS, world["planner"].backbone_hash,
                                    world["geofence"]).to_send.dollars
        budget = 0.4 * estimate
        run = _label(world, spec, budget_usd=budget)
    n = len(run.plan.plan.send)
    assert 0 < run.sent < n and run.sent + run.budget_stopped == n
    assert sum(len(b["requests"]) for b in api.batch_creates) == run.sent  # what the budget stopped never left
    cat = Catalog(world["catalog"])
    usage = cat.read_table("label_usage").to_pandas()
    mine = usage[usage.request_key.isin(set(run.plan.plan.keys.values()))]
    assert len(mine) == run.sent and mine.dollars.sum() == pytest.approx(run.dollars) and run.dollars <= budget
    assert mine.output_tokens.eq(60).all() and mine.budget_key.isna().all()
    batches = cat.read_table("label_batches").to_pandas()
    [batch_id] = api.batches
    rows = batches[batches.batch_id == batch_id]
    assert sorted(rows.state) == ["collected", "submitted"]
    [intent_id] = rows.intent_id[rows.state == "submitted"]
    [intent] = batches[(batches.intent_id == intent_id) & (batches.state == "intent")].itertuples()
    assert list(intent.custom_ids) == [r["custom_id"] for r in api.batch_creates[0]["requests"]]


def _refresh_config(world, path: Path, changes: dict) -> Path:
    """A refresh over the module's world and catalog at the planner the fixture trained (its settings are the
    quick ones, so ingestion and the planner are read from the cache), stopping after labeling."""
    from clap.refresh.template import world_config

    values = yaml.safe_load(world_config(world["world"], path, quick=True))
    values.update(catalog=world["catalog"], report=str(path.parent / "report"), until="label", **changes)
    path.write_text(yaml.safe_dump(values))
    return path


@pytest.mark.faults  # two refreshes through the fake API's server: a minute
def test_a_refresh_that_spent_its_labeling_budget_and_failed_sends_nothing_when_rerun(world, tmp_path, monkeypatch):
    from tests.fakes.messages_api import status

    def outage_first(body):  # the first request meets an outage, the others are answered
        return status(529) if len(api.message_requests) == 1 else {"segments": []}

    api = FakeMessagesAPI(outage_first)
    # $0.05: two answers at the fake's usage ($0.031 with the prefix written, then $0.024) spend it
    config = _refresh_config(world, tmp_path / "refresh.yaml", {"labeling": {
        "labeler": "claude", "budget_usd": 0.05, "allowed_failures": 0,
        "settings": {"max_retries": 0, "max_concurrency": 1, "requests_per_minute": 6000.0,
                     "image_width": 288, "image_height": 162}}})
    runner = CliRunner()
    with serve(api) as url:
        monkeypatch.setenv("ANTHROPIC_BASE_URL", url)
        monkeypatch.setenv("ANTHROPIC_API_KEY", "test-key")
        failed = runner.invoke(_app(), ["refresh", "--config", str(config)])
        reason = " ".join(failed.output.split())
        assert failed.exit_code == 1 and "refresh stopped at stage label:" in reason, reason
        run_id = re.search(r"clap rerun ([0-9a-f-]{36})", reason).group(1)
        sent = len(api.message_requests)
        assert sent == 3  # the outage's one, then two answers: the budget stopped the rest
        rerun = runner.invoke(_app(), ["rerun", run_id])
        assert rerun.exit_code == 0, rerun.output
    assert len(api.message_requests) == sent  # the budget was the first run's, and it is spent
    usage = Catalog(world["catalog"]).read_table("label_usage").to_pandas()
    paid = usage[usage.budget_key == f"refresh:{run_id}"]
    assert len(paid) == 2 and paid.dollars.sum() >= 0.05
    from prefect.client.orchestration import get_client

    from flows.label import BUDGET_TAG

    rerun_id = re.search(r"^run ([0-9a-f-]{36})$", rerun.output, re.M).group(1)
    with get_client(sync_client=True) as client:
        assert f"{BUDGET_TAG}{run_id}" in client.read_flow_run(rerun_id).tags


def test_a_rerun_of_a_rerun_spends_the_first_runs_budget():
    from flows.label import BUDGET_TAG, first_run_id

    assert first_run_id("a", ["clap", "refresh"]) == "a"
    assert first_run_id("b", ["rerun-of-a", BUDGET_TAG + "a"]) == "a"  # the tag a rerun of b would carry on


# -- killed with SIGKILL, run again ---------------------------------------------------------------------------------

def _clap(args: list[str], env: dict[str, str], timeout: int = 600) -> subprocess.CompletedProcess:
    """`clap ARGS` in its own process group (a fault plan kills the group), on the test harness's Prefect API,
    which lives outside the group and so outlives the kill (and spares the command starting an API of its own)."""
    from prefect.settings import PREFECT_API_URL

    return subprocess.run([sys.executable, "-m", "clap_cli.main", *args], cwd=REPO, capture_output=True, text=True,
                          env={**os.environ, "PREFECT_API_URL": PREFECT_API_URL.value(), **env}, timeout=timeout,
                          start_new_session=True)


REPO = Path(__file__).resolve().parents[2]


def _label_args(world, *options: str) -> list[str]:
    return ["label", "--catalog", world["catalog"], "--labeler", "claude", "--map", world["geofence"], *options]


def _killed(result: subprocess.CompletedProcess, faults: Path, point: str) -> None:
    assert result.returncode == -signal.SIGKILL, result.stdout[-3000:] + result.stderr[-3000:]
    assert (faults / "killed").read_text().split("\t")[0] == point


@pytest.mark.faults  # a SIGKILLed labeling run and its rerun
def test_a_batch_run_killed_right_after_create_is_adopted_by_the_rerun_and_paid_once(world, oracle_api, tmp_path,
                                                                                      monkeypatch):
    from clap.labeling.batch import parse_custom_id
    from clap.labeling.store import request_history
    from clap_cli.labeling import _label_spec

    api = FakeMessagesAPI(oracle_api[0].answer_fn, in_progress_polls=0)  # the command polls every 30 s
    faults = tmp_path / "faults"
    faults.mkdir()
    with serve(api) as url:
        env = {"ANTHROPIC_BASE_URL": url, "ANTHROPIC_API_KEY": "test-key"}
        plan = {"dir": str(faults), "kill": "label:batch:created", "at": 1}
        killed = _clap(_label_args(world, "--mode", "batch", "--image-size", "416x234"),
                       {**env, "CLAP_FAULTS": json.dumps(plan)})
        _killed(killed, faults, "label:batch:created")
        [create] = api.batch_creates
        assert api.polls == 0  # killed before its id was recorded, let alone polled
        for name, value in env.items():
            monkeypatch.setenv(name, value)
        rerun = _label(world, _label_spec("claude", "batch", None, "416x234", "tool", None, None))
    assert len(api.batch_creates) == 1 and len(api.batches) == 1 and api.batch_lists >= 1
    keys = {parse_custom_id(r["custom_id"])[0] for r in create["requests"]}
    assert rerun.resumed == len(keys) and rerun.sent == 0  # answered by the batch it found, none sent anew
    cat = Catalog(world["catalog"])
    requests = request_history(cat, "claude")
    mine = requests[requests.request_key.isin(keys)]
    assert len(mine) == len(keys) and mine.route_id.is_unique and set(mine.outcome) == {"labelled"}
    usage = cat.read_table("label_usage").to_pandas()
    assert len(usage[usage.request_key.isin(keys)]) == len(keys)  # each answer paid and recorded once
    batches = cat.read_table("label_batches").to_pandas()
    [batch_id] = api.batches
    assert sorted(batches.state[batches.batch_id == batch_id]) == ["collected", "submitted"]  # adopted
    [adopted] = batches[(batches.batch_id == batch_id) & (batches.state == "submitted")].itertuples()
    [intent] = batches[(batches.intent_id == adopted.intent_id) & (batches.state == "intent")].itertuples()
    assert list(adopted.route_ids) == list(intent.route_ids)  # as its own run would have recorded it


@pytest.mark.faults  # a SIGKILLed labeling run and its rerun
def test_a_sync_run_killed_after_an_answer_resends_nothing_it_was_answered(world, oracle_api, tmp_path, monkeypatch):
    from tests.fakes.messages_api import route_id_of
    from clap_cli.labeling import _label_spec

    api = FakeMessagesAPI(oracle_api[0].answer_fn)
    faults = tmp_path / "faults"
    faults.mkdir()
    point = "files:label_journal:renamed"
    with serve(api) as url:
        env = {"ANTHROPIC_BASE_URL": url, "ANTHROPIC_API_KEY": "test-key"}
        killed = _clap(_label_args(world, "--mode", "sync", "--concurrency", "1", "--rpm", "6000", "--image-size",
                                   "448x252"), {**env, "CLAP_FAULTS": json.dumps({"dir": str(faults), "kill": point,
                                                                                 "at": 2})})
        _killed(killed, faults, point)
        assert len(api.message_requests) == 2  # one worker: nothing was in flight when the second answer was kept
        for name, value in env.items():
            monkeypatch.setenv(name, value)
        spec = _label_spec("claude", "sync", None, "448x252", "tool", 1, 6000.0)
        rerun = _label(world, spec)
    assert rerun.recovered == 2 and rerun.sent == len(rerun.plan.plan.send) > 0
    sent = Counter(route_id_of(body)[0] for body in api.message_requests)
    assert len(sent) == 2 + rerun.sent and set(sent.values()) == {1}  # every route asked once, over both runs
    usage = Catalog(world["catalog"]).read_table("label_usage").to_pandas()
    mine = usage[usage.request_key.isin({rerun.plan.plan.keys[r] for r in sent})]
    assert len(mine) == len(sent) and mine.request_key.is_unique  # and each paid answer recorded once
    assert _label(world, spec).sent == 0
