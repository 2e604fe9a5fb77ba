"""From a local VLM folder to a trained and evaluated prompt with three commands, on tiny random Qwen2.5-VL and
Qwen3-VL models saved as model folders: `clap planner train --backbone`, `clap prompts train`, `clap evaluate`,
through Prefect, on the tiny world."""

from __future__ import annotations

import json
import shutil

import pytest
from typer.testing import CliRunner

from clap.catalog import Catalog
from clap.planner.artifacts import latest_planner
from clap.planner.loading import load_backbone
from clap_cli.main import app
from tests.fakes.planners import ingested_world, write_tiny_vlm

pytestmark = [pytest.mark.usefixtures("prefect_harness"), pytest.mark.slow]
METHODS = "frozen,soft_prompt,clap_paper,clap"
SIZES = ("--front-size", "32x64", "--side-size", "16x32")


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module", params=["qwen2_5_vl", "qwen3_vl"])
def run(request, tmp_path_factory):
    family = request.param
    tmp = tmp_path_factory.mktemp(family)
    world, catalog = ingested_world(tmp)
    model_dir = write_tiny_vlm(family, tmp / "model")
    trained = invoke("planner", "train", "--world", world, "--catalog", catalog, "--backbone", family,
                     "--model-dir", model_dir, "--epochs", 2, *SIZES)
    assert trained.exit_code == 0, trained.output
    prompts = invoke("prompts", "train", "--world", world, "--catalog", catalog, "--backbone", family,
                     "--methods", METHODS, "--stage1-epochs", 2, "--stage2-epochs", 2)
    assert prompts.exit_code == 0, prompts.output
    evaluated = invoke("evaluate", "--catalog", catalog, "--backbone", family, "--json")
    assert evaluated.exit_code == 0, evaluated.output
    return family, world, catalog, model_dir, prompts.output, json.loads(evaluated.output.strip().splitlines()[-1])


def test_three_commands_train_and_evaluate_every_method_on_the_vlm(run):
    family, _, catalog, model_dir, _, doc = run
    cat = Catalog(catalog)
    ref = latest_planner(cat, kind=family)
    assert ref.kind == family and ref.model_dir == str(model_dir.resolve())
    assert set(doc["methods"]) == set(METHODS.split(","))
    ev = cat.read_table("evaluation").to_pandas()
    assert set(ev.backbone_hash) == {ref.backbone_hash}
    prompts = cat.read_table("prompts").to_pandas()
    assert set(prompts.method) == {"soft_prompt", "clap_paper", "clap"}
    assert set(prompts.backbone_hash) == {ref.backbone_hash}
    # the frozen weights are the ones the row records, after every job
    assert load_backbone(cat, ref).weights_hash() == ref.backbone_hash
    row = cat.read_table("planners").to_pandas().iloc[0]
    template = json.loads(row.config_json)["template"]
    assert template["front_hw"] == [32, 64] and template["suffix_tokens"] > 0  # sized when the decoder trained


def test_a_rerun_trains_nothing_and_the_report_draws_the_vlm(run, tmp_path):
    family, world, catalog, _, _, _ = run
    again = invoke("prompts", "train", "--world", world, "--catalog", catalog, "--backbone", family,
                   "--methods", METHODS, "--stage1-epochs", 2, "--stage2-epochs", 2)
    assert again.exit_code == 0 and "(0 trained," in again.output, again.output
    report = invoke("evaluate", "--catalog", catalog, "--backbone", family, "--out", tmp_path / "report")
    assert report.exit_code == 0, report.output
    for name in ("report.md", "trajectories.png", "embedding_challenging.png"):
        assert (tmp_path / "report" / name).stat().st_size > 0


def test_a_missing_or_wrong_model_folder_is_one_line(run, tmp_path):
    family, world, catalog, model_dir, _, _ = run
    missing = invoke("prompts", "train", "--world", world, "--catalog", catalog, "--backbone", family,
                     "--model-dir", tmp_path / "nowhere")
    assert missing.exit_code == 1 and "is not a folder" in missing.output
    assert len(missing.output.strip().splitlines()) == 1
    other = "qwen3_vl" if family == "qwen2_5_vl" else "qwen2_5_vl"
    wrong = invoke("planner", "train", "--world", world, "--catalog", catalog, "--backbone", other,
                   "--model-dir", model_dir)
    assert wrong.exit_code == 1 and f"holds a '{family}' model" in wrong.output
    # a folder that moved and now holds other weights is refused by the hash the planners row records
    changed = tmp_path / "changed"
    shutil.copytree(model_dir, changed)
    write_tiny_vlm(family, changed, seed=7)
    refused = invoke("evaluate", "--catalog", catalog, "--backbone", family, "--model-dir", changed,
                     "--out", tmp_path / "r2")
    assert refused.exit_code == 1 and "not the" in refused.output and "its planners row records" in refused.output


def test_the_demo_runs_on_a_vlm_folder(tmp_path):
    model_dir = write_tiny_vlm("qwen2_5_vl", tmp_path / "model")
    # no rain or dusk: the shifted views load through the same path for every backbone (test_flow_demo runs them)
    result = invoke("demo", "--workdir", tmp_path / "demo", "--preset", "tiny", "--quick", "--methods", "frozen,clap",
                    "--backbone", "qwen2_5_vl", "--model-dir", model_dir, *SIZES, "--conditions", "none")
    assert result.exit_code == 0, result.output
    assert "augmented (" not in result.output and not (tmp_path / "demo" / "catalog" / "augmented").exists()
    assert "## Table 3" not in (tmp_path / "demo" / "report" / "report.md").read_text()
    # the diagnostics run on the VLM too; its weights are never trained, so there is no fine-tuned bound
    assert "roadblock probe" in result.output and "not measured" in result.output
    cat = Catalog(tmp_path / "demo" / "catalog")
    assert set(cat.read_table("planners").to_pandas().kind) == {"qwen2_5_vl"}
    assert set(cat.read_table("predictions").to_pandas().split) == {"pretrain", "trainval", "test"}
