"""The whole pipeline on the tiny world under Prefect, every CLAP method included, run once and read by every test
here: `clap demo` again and `clap refresh` on its refresh.yaml retrain nothing."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from clap.catalog import Catalog
from clap.methods.registry import ALL_METHODS as EVAL_METHODS
from clap.refresh.budgets import QUICK_PROMPTS
from clap.refresh.template import TemplateOptions
from clap.sim.presets import preset

pytestmark = [pytest.mark.usefixtures("prefect_harness"), pytest.mark.slow]
SEEDS = (0, 1)
# Table 3's views: clear, the editor's shifts, the world's own
DEMO_VIEWS = ("clear", "rain/edited", "dusk/edited", "rain/world", "dusk/world")


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    """One demo run that every test here reads (and `clap demo` reruns with the same choices)."""
    from flows.demo import demo_flow

    workdir = tmp_path_factory.mktemp("demo")
    options = TemplateOptions(methods=EVAL_METHODS, seeds=len(SEEDS), quick=True, world_views=True)
    return workdir, demo_flow(str(workdir), preset("tiny"), 0, options, show_progress=False)


def _oracle_partition(catalog: Catalog):
    """The prompts train on the oracle's rows; the demo's kinematic labeler writes rows of its own beside them."""
    part = catalog.read_table("partition").to_pandas()
    return part[part.source == "oracle"]


def _state(catalog: Catalog) -> dict:
    return {name: catalog.version(name) for name in ("frames", "samples", "planners", "predictions", "planner_diagnostics",
                                                     "partition", "validation_split", "prompts", "evaluation",
                                                     "segments", "label_requests", "partition_decisions",
                                                     "augmented_frames")}


def test_the_pipeline_fills_the_catalog(demo_dir):
    workdir, run = demo_dir
    cat = Catalog(workdir / "catalog")
    assert cat.read_table("planners").num_rows == 1
    trained_by = cat.lineage("planners").extra  # weights depend on the CPU kernels torch used: say which
    assert trained_by["cpu_capability"] and trained_by["torch_version"] and trained_by["torch_threads"] >= 1
    preds = cat.read_table("predictions").to_pandas()
    assert set(preds.method) == {"frozen", "constant_velocity"} and set(preds.split) == {"pretrain", "trainval", "test"}
    samples = cat.read_table("samples").num_rows
    assert len(preds) == 2 * samples
    assert (preds.backbone_hash == run.planner.backbone_hash).all()
    for key in ("hard_ade", "normal_ade", "cv_normal_ade", "probe_accuracy", "finetune_hard_ade"):
        assert key in run.diagnostics
    assert run.diagnostics["finetune_hard_ade"] is not None  # the reference planner's weights can be fine-tuned
    assert (workdir / "world" / "world.json").exists()


def test_every_method_is_trained_per_roadblock_and_seed_and_evaluated_on_test_only(demo_dir):
    workdir, run = demo_dir
    cat = Catalog(workdir / "catalog")
    partition = _oracle_partition(cat)
    roadblocks = sorted(partition.roadblock_id.unique())
    assert len(roadblocks) == len(preset("tiny").scenario_types)
    ev = cat.read_table("evaluation").to_pandas()
    assert set(ev.method) == set(EVAL_METHODS) and set(ev.split) == {"test"}
    assert {"hard", "normal"} <= set(ev.subset)
    for method in EVAL_METHODS:
        rows = ev[(ev.method == method) & (ev.subset == "hard")]
        seeds = {0} if method in ("frozen", "notice") else set(SEEDS)
        assert set(rows.seed) == seeds and sorted(rows.roadblock_id.unique()) == roadblocks, method
    # a hard row counts exactly the partition's challenging test frames of its roadblock
    test = partition[partition.split == "test"]
    frozen = ev[(ev.method == "frozen") & (ev.subset == "hard")].set_index("roadblock_id").n_frames
    assert frozen.to_dict() == test[test.is_challenging].groupby("roadblock_id").size().to_dict()
    prompts = cat.read_table("prompts").to_pandas()
    assert set(prompts.method) == set(EVAL_METHODS) - {"frozen", "notice"}
    assert len(prompts[prompts.method == "clap_paper"]) == len(roadblocks) * len(SEEDS)
    assert set(prompts[prompts.method == "merged"].roadblock_id) == {"__merged__"}
    assert set(prompts[prompts.method == "clap_merged"].roadblock_id) == {"__merged__"}
    # each method trained with its own changes on top of the run's shared budget
    clap_settings = json.loads(prompts[prompts.method == "clap"].settings_json.iloc[0])
    paper_settings = json.loads(prompts[prompts.method == "clap_paper"].settings_json.iloc[0])
    assert clap_settings["mixture"]["k"] > 0 and paper_settings["mixture"] is None
    gated_settings = json.loads(prompts[prompts.method == "clap_gated"].settings_json.iloc[0])
    assert gated_settings["gate"]["threshold"] == 0.9 and paper_settings["gate"] is None
    assert (clap_settings["m"], clap_settings["stage2_epochs"]) == (paper_settings["m"], paper_settings["stage2_epochs"])
    assert (prompts.backbone_hash == run.planner.backbone_hash).all()
    assert run.refresh.train.trained == len(run.refresh.train.job_states)
    assert set(run.refresh.means) == set(EVAL_METHODS)
    report = workdir / "report"
    for name in ("report.md", "methods.png", "roadblocks.png", "trajectories.png", "embedding_roadblocks.png",
                 "embedding_challenging.png"):
        assert (report / name).stat().st_size > 0, name
    text = (report / "report.md").read_text()
    assert "Table 2: ablation of the two stages of `clap`" in text and "per-frame rule on the evaluation labels" in text


def test_the_demo_augments_and_table_3_compares_the_views(demo_dir):
    from clap.augment.store import current_rows

    workdir, run = demo_dir
    cat = Catalog(workdir / "catalog")
    rows = current_rows(cat)
    partition = _oracle_partition(cat)
    assert set(rows.editor) == {"classical"} and set(rows.condition) == {"rain", "dusk"}
    assert set(rows.token) == set(partition[partition.split != "pretrain"].token)  # every partitioned frame, twice
    assert run.refresh.augment.counts.edited == len(rows)
    ev = cat.read_table("evaluation").to_pandas()
    views = ev.groupby("method").view.agg(set).to_dict()
    # the world's own weather always; an edited view wherever the gate kept an edit of a test frame
    kept = {f"{c}/edited" for c in rows[(rows.split == "test") & (rows.status == "kept")].condition}
    assert views["frozen"] == {"clear", "rain/world", "dusk/world"} | kept and kept <= set(DEMO_VIEWS)
    assert views["clap_merged"] == {"clear"}  # shifted views go to the methods Table 3 compares only
    # clap_aug trains on the originals and their kept trainval edits
    prompts = cat.read_table("prompts").to_pandas()
    n = prompts.groupby("method").n_train_frames.sum()
    assert n["clap_aug"] > n["clap"]
    text = (workdir / "report" / "report.md").read_text()
    assert "## Table 3: matched and shifted conditions" in text and "## Augmentation" in text
    assert (workdir / "report" / "augmentation.jpg").stat().st_size > 0


def test_clap_demo_again_trains_and_commits_nothing_and_says_what_each_stage_did(demo_dir):
    """`clap demo` with the fixture's choices on its workdir: the world is reused, every stage is cached and nothing
    is committed; its lines name each stage's figures."""
    import re

    from clap_cli.main import app

    workdir, first = demo_dir
    cat = Catalog(workdir / "catalog")
    before = _state(cat)
    marker = (workdir / "world" / "world.json").stat().st_mtime_ns
    result = CliRunner().invoke(app, ["demo", "--workdir", str(workdir), "--preset", "tiny", "--seed", "0", "--quick",
                                      "--methods", ",".join(EVAL_METHODS), "--seeds", str(len(SEEDS))])
    assert result.exit_code == 0, result.output
    assert _state(cat) == before
    assert (workdir / "world" / "world.json").stat().st_mtime_ns == marker
    text = " ".join(result.output.split())
    jobs = re.search(r"prompt jobs: (\d+) \((\d+) trained\)", text)
    assert jobs and int(jobs.group(1)) == len(first.refresh.train.job_states) and jobs.group(2) == "0", text
    ingested = re.findall(r"ingested (\w+): .*? \((\d+) of (\d+) logs cached\)", text)
    assert {split for split, _, _ in ingested} == {"pretrain", "trainval", "test"}, text
    assert all(cached == logs for _, cached, logs in ingested), text
    # which world the figures are from (seed 0 is the one the presets were chosen on: the command says so)
    assert "world: preset 'tiny' seed 0" in text and "of world 'tiny' seed 0" in text
    assert f"refresh config: {first.config}" in text and "roadblock probe" in text
    assert "labeled routes (kinematic)" in text and "$0.00" in text
    assert "partition kinematic against the oracle's: precision" in text
    edits = re.search(r"augmented \(classical editor; rain, dusk\): ([\d,]+) frame edits \(([\d,]+) cached\)", text)
    assert edits and edits.group(1) == edits.group(2) != "0", text
    assert "clap_random_dir" in text and "report: " in text


def test_the_demo_is_its_refresh_yaml_and_running_that_again_executes_nothing(demo_dir):
    """`clap demo` wrote the refresh.yaml it ran: `clap refresh --config` on it finds every piece of work in the
    cache (each log, the planner and its predictions, every edit and prompt job) and commits nothing."""
    import re

    from benchmarks.refresh_incremental import _counts
    from clap.refresh.config import load
    from clap_cli.main import app

    workdir, first = demo_dir
    config = workdir / "refresh.yaml"
    assert first.config == str(config) and load(config).prompts.methods == tuple(EVAL_METHODS)
    cat = Catalog(workdir / "catalog")
    before = _state(cat)
    result = CliRunner().invoke(app, ["refresh", "--config", str(config)])
    assert result.exit_code == 0, result.output
    run_id = re.search(r"^run ([0-9a-f-]{36})$", result.output, re.M).group(1)
    work = _counts(run_id)["work"]
    assert work.get("Cached", 0) > 0 and set(work) == {"Cached"}, work
    assert _state(cat) == before


def test_planner_diagnose_json_has_the_documented_keys(demo_dir):
    from clap_cli.main import app

    workdir, first = demo_dir
    result = CliRunner().invoke(app, ["planner", "diagnose", "--world", str(workdir / "world"),
                                      "--catalog", str(workdir / "catalog"), "--json"])
    assert result.exit_code == 0, result.output
    metrics = json.loads(result.output.strip().splitlines()[-1])
    assert {"hard_ade", "normal_ade", "cv_normal_ade", "probe_accuracy", "finetune_hard_ade"} <= set(metrics)


def test_evaluate_json_prints_the_mean_over_seeds_per_method(demo_dir):
    from clap_cli.main import app

    workdir, first = demo_dir
    result = CliRunner().invoke(app, ["evaluate", "--catalog", str(workdir / "catalog"), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.output.strip().splitlines()[-1])
    assert set(doc) == {"methods", "gates"} and set(doc["methods"]) == set(EVAL_METHODS)
    # the gated methods, and only those, report the rule's hit rates on the test labels
    assert set(doc["gates"]) == {"soft_prompt_gated", "clap_gated", "lora_gated"}
    for rates in doc["gates"].values():
        assert 0 <= rates["hard_on"] <= 1 and 0 <= rates["normal_on"] <= 1
    safety = {"collision_rate", "hard_collision_rate", "nc", "dac", "ep", "ttc", "comfort", "pdm", "n_scored"}
    for name, entry in doc["methods"].items():
        assert set(entry) == {"hard", "normal", "overall"} | safety
        assert entry["hard"] == pytest.approx(first.refresh.means[name]["hard"])
        # the world's logs carry anns and its map a drivable area: every method's plans were checked against both
        assert entry["n_scored"] > 0 and 0 <= entry["collision_rate"] <= 1 and 0 < entry["pdm"] <= 1, (name, entry)
        assert 0 <= entry["dac"] <= 1 and 0 <= entry["ep"] <= 1
    ev = Catalog(workdir / "catalog").read_table("evaluation").to_pandas()
    clear = ev[(ev.view == "clear") & ev.subset.isin(["hard", "normal"])]
    # the same frames for every method (those whose 4 s of scene is whole), most of the held-out ones
    scored = clear.groupby(["method", "seed"]).n_scored.sum()
    assert scored.nunique() == 1 and scored.iloc[0] > 0.8 * clear.groupby(["method", "seed"]).n_frames.sum().iloc[0]
    assert "## Safety beside ADE" in (workdir / "report" / "report.md").read_text()
    hard = ev[(ev.method == "clap_paper") & (ev.subset == "hard")]
    per_seed = [(g.ade * g.n_frames).sum() / g.n_frames.sum() for _, g in hard.groupby("seed")]
    assert doc["methods"]["clap_paper"]["hard"] == pytest.approx(sum(per_seed) / len(per_seed))


def test_prompt_jobs_train_on_trainval_and_never_see_test_frames(demo_dir):
    from clap.partition.frames import load_frames
    from clap.planner.loading import reference_config

    workdir, run = demo_dir
    cat = Catalog(workdir / "catalog")
    part = _oracle_partition(cat).set_index("token")
    rb = sorted(part.roadblock_id.unique())[0]
    cameras = reference_config(run.planner.config).cameras
    train = load_frames(cat, cameras, run.refresh.train.partition_version, [rb], "train", "test")
    held = load_frames(cat, cameras, run.refresh.train.partition_version, [rb], "eval", "test")
    assert set(part.loc[train.data.tokens, "split"]) == {"trainval"}
    assert set(part.loc[held.data.tokens, "split"]) == {"test"}
    assert train.challenging.tolist() == part.loc[train.data.tokens, "is_challenging"].tolist()
    assert (train.fine_codes[~train.challenging] == 0).all() and (train.fine_codes[train.challenging] > 0).all()


def test_a_gated_job_stores_its_gate_and_reports_what_it_gated(demo_dir):
    import dataclasses

    from clap.jobs.run import PromptJob, run_job
    from clap.methods.settings import GateSettings
    from clap.prompting.prompt_set import load_prompts

    workdir, run = demo_dir
    cat = Catalog(workdir / "catalog")
    rb = sorted(_oracle_partition(cat).roadblock_id.unique())[0]
    settings = dataclasses.replace(QUICK_PROMPTS, gate=GateSettings(threshold=0.5))
    result = run_job(cat, run.planner, PromptJob(rb, "clap_paper", 0, "test"), settings,
                     run.refresh.train.partition_version, run.refresh.train.validation_version, [rb], {})
    assert load_prompts(cat, result.prompts, "clap_paper").gate is not None
    rows = {r.subset: r.n_frames for r in result.rows}
    gated = rows.get("hard_gated_on", 0) + rows.get("normal_gated_on", 0)
    assert 0 <= rows.get("hard_gated_on", 0) <= rows["hard"] and gated <= rows["hard"] + rows.get("normal", 0)
    ungated = run_job(cat, run.planner, PromptJob(rb, "clap_paper", 0, "test"), QUICK_PROMPTS,
                      run.refresh.train.partition_version, run.refresh.train.validation_version, [rb], {})
    assert not {"hard_gated_on", "normal_gated_on"} & {r.subset for r in ungated.rows}


def test_promotion_scores_pairs_as_the_evaluation_did_and_rollback_restores_the_frozen_planner(demo_dir, tmp_path):
    """The real scorer on the demo's trained pairs through `clap prompts promote`: its held-out numbers are the
    evaluation table's, the rule decides per roadblock, and every command of the registry works on the result."""
    import shutil

    from clap_cli.main import app

    workdir, _ = demo_dir
    catalog = tmp_path / "catalog"
    shutil.copytree(workdir / "catalog", catalog)  # the module's catalog stays as the other tests expect it
    # the demo's refresh promoted its product method's pairs; this test starts from a registry that names none
    assert Catalog(catalog).version("prompt_registry") is not None
    shutil.rmtree(catalog / "tables" / "prompt_registry")
    invoke = lambda *a: CliRunner().invoke(app, [str(x) for x in a])  # noqa: E731
    dry = invoke("prompts", "promote", "--catalog", catalog, "--method", "clap", "--dry-run")
    assert dry.exit_code == 0, dry.output
    assert "dry run: nothing recorded" in dry.output and Catalog(catalog).version("prompt_registry") is None

    done = invoke("prompts", "promote", "--catalog", catalog, "--method", "clap", "--normal-tolerance", "1.0")
    assert done.exit_code == 0, done.output
    assert "prompt_registry v0" in done.output
    cat = Catalog(catalog)
    rows = cat.read_table("prompt_registry").to_pandas()
    ev = cat.read_table("evaluation").to_pandas()
    ev = ev[(ev.split == "test") & (ev.view == "clear") & (ev.partition_source == "oracle")
            & (ev.eval_partition_source == "oracle")]
    assert set(rows.roadblock_id) == set(ev[ev.method == "clap"].roadblock_id)
    for r in rows.itertuples():
        for who, method, seed in (("candidate", "clap", 0), ("incumbent", "frozen", 0)):
            for subset in ("hard", "normal"):
                want = ev[(ev.method == method) & (ev.seed == seed) & (ev.roadblock_id == r.roadblock_id)
                          & (ev.subset == subset)]
                assert len(want) == 1 or subset == "normal", (r.roadblock_id, method, subset)  # every one has hard
                if len(want):
                    assert getattr(r, f"{who}_{subset}_ade") == pytest.approx(float(want.ade.iloc[0]), rel=1e-5)
        better = r.candidate_hard_ade < r.incumbent_hard_ade
        assert r.outcome == ("promoted" if better else "kept"), r.reason
    promoted = rows[rows.outcome == "promoted"].roadblock_id.tolist()
    assert promoted, "the tiny demo's clap beat frozen nowhere: the test needs one promotion to roll back"

    current = invoke("prompts", "current", "--catalog", catalog, "--json")
    assert current.exit_code == 0, current.output
    strict = lambda text: json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} is not JSON"))  # noqa: E731
    shown = {r["roadblock_id"]: r for r in strict(current.output)}
    assert all(r["seed"] is None and r["path"] is None for r in shown.values() if r["method"] == "frozen")
    assert all(shown[rb]["method"] == "clap" for rb in promoted)
    again = invoke("prompts", "promote", "--catalog", catalog, "--method", "clap", "--normal-tolerance", "1.0",
                   "--roadblocks", promoted[0])
    assert again.exit_code == 0 and "nothing to decide" in again.output, again.output

    back = invoke("prompts", "rollback", "--catalog", catalog, "--roadblock", promoted[0])
    assert back.exit_code == 0 and "to frozen" in back.output, back.output
    current = strict(invoke("prompts", "current", "--catalog", catalog, "--json").output)
    assert {r["roadblock_id"]: r["method"] for r in current}[promoted[0]] == "frozen"
    history = invoke("prompts", "history", "--catalog", catalog, "--roadblock", promoted[0])
    assert history.exit_code == 0 and "rolled_back" in history.output and "promoted" in history.output
    refused = invoke("prompts", "rollback", "--catalog", catalog, "--roadblock", promoted[0])
    assert refused.exit_code == 1 and "nothing to roll back" in refused.output


def test_a_vehicle_driving_the_test_split_through_the_service_scores_what_the_evaluation_did(demo_dir, tmp_path):
    """The V2X loop's proof: a vehicle replays the test logs through lookup -> fetch -> apply -> predict against a
    real service over the demo's registry; on every roadblock its ADE over the frames the evaluation scored equals
    the evaluation's row for the pair the registry names (and the frozen planner's where it names none)."""
    from clap.navsim.roadblocks import make_strategy
    from clap.partition.frames import read_partition
    from clap.planner.loading import load_backbone
    from clap.promote.registry import current_pairs
    from clap.v2x.client import V2XClient
    from clap.v2x.drive import drive_split
    from clap.v2x.service import build_app
    from clap.v2x.tokens import TokenStore
    from tests.fixtures.v2x_server import serving

    workdir, run = demo_dir
    cat = Catalog(workdir / "catalog")
    backbone = run.planner.backbone_hash
    store = TokenStore(tmp_path / "tokens.json")
    _, token = store.create("car-1", ["prompts:read"])
    app = build_app(cat, make_strategy("geofence", workdir / "world" / "maps" / "roadblocks.geojson"), store)
    with serving(app) as url, V2XClient(url, token, backbone, tmp_path / "cache") as car:
        driven, summary = drive_split(workdir / "world", "test", car, load_backbone(cat, run.planner),
                                      show_progress=False)
    pairs = {rb: p for rb, p in current_pairs(cat, backbone).items() if not p.frozen}
    assert pairs and summary.with_pair > 0 and summary.bare == {"frozen": summary.frames - summary.with_pair}
    driven = driven.set_index("token")
    ev = cat.read_table("evaluation").to_pandas()
    ev = ev[(ev.split == "test") & (ev.view == "clear") & ev.subset.isin(["hard", "normal"])]
    checked = 0
    for rb in sorted(set(ev.roadblock_id) - {"__merged__"}):
        pair = pairs.get(rb)
        rows = ev[(ev.roadblock_id == rb) & (ev.prompts_path == pair.path)] if pair else ev[
            (ev.roadblock_id == rb) & (ev.method == "frozen")]
        for row in rows.itertuples(index=False):
            part = read_partition(cat, int(row.partition_version), row.eval_partition_source)
            held = part[(part.split == "test") & (part.roadblock_id == rb)
                        & (part.is_challenging == (row.subset == "hard"))]
            mine = driven.loc[held.token]
            assert (mine.drove == (pair.method if pair else "frozen")).all(), rb
            assert len(mine) == row.n_frames and abs(mine.ade.mean() - row.ade) <= 1e-6, (rb, row.subset)
            checked += 1
    assert checked >= 2 * len(pairs)
