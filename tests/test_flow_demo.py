"""The whole pipeline on the tiny world under Prefect: a rerun with nothing changed retrains nothing."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from clap.catalog import Catalog
from clap.planner.pipeline import PlannerSettings
from clap.planner.train import TrainSettings
from clap.sim.presets import preset

pytestmark = pytest.mark.usefixtures("prefect_harness")
FAST = PlannerSettings(pretrain=TrainSettings(epochs=1), finetune=TrainSettings(epochs=1, hint_rate=0.0))


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    from flows.demo import demo_flow

    workdir = tmp_path_factory.mktemp("demo")
    first = demo_flow(str(workdir), preset("tiny"), 0, FAST, show_progress=False)
    return workdir, first


def _state(catalog: Catalog) -> dict:
    return {name: catalog.version(name) for name in ("frames", "samples", "planners", "predictions", "planner_reports")}


def test_the_pipeline_fills_the_catalog(demo_dir):
    workdir, run = demo_dir
    cat = Catalog(workdir / "catalog")
    assert cat.read_table("planners").num_rows == 1
    preds = cat.read_table("predictions").to_pandas()
    assert set(preds.method) == {"frozen", "constant_velocity"} and set(preds.split) == {"pretrain", "trainval", "test"}
    samples = cat.read_table("samples").num_rows
    assert len(preds) == 2 * samples
    assert (preds.backbone_hash == run.planner.backbone_hash).all()
    for key in ("hard_ade", "normal_ade", "cv_normal_ade", "probe_accuracy", "finetune_hard_ade"):
        assert key in run.report
    assert (workdir / "world" / "world.json").exists()


def test_a_rerun_with_nothing_changed_trains_and_commits_nothing(demo_dir):
    from flows.demo import demo_flow

    workdir, first = demo_dir
    cat = Catalog(workdir / "catalog")
    before = _state(cat)
    marker = (workdir / "world" / "world.json").stat().st_mtime_ns
    second = demo_flow(str(workdir), preset("tiny"), 0, FAST, show_progress=False)
    assert _state(cat) == before
    assert second.planner == first.planner and second.report == first.report
    assert all(run.cached == run.commit.n_logs for run in second.ingests.values())
    assert (workdir / "world" / "world.json").stat().st_mtime_ns == marker


def test_planner_report_json_has_the_documented_keys(demo_dir):
    from flows.cli import app

    workdir, first = demo_dir
    result = CliRunner().invoke(app, ["planner", "report", "--world", str(workdir / "world"),
                                      "--catalog", str(workdir / "catalog"), "--json"])
    assert result.exit_code == 0, result.output
    metrics = json.loads(result.output.strip().splitlines()[-1])
    assert {"hard_ade", "normal_ade", "cv_normal_ade", "probe_accuracy", "finetune_hard_ade"} <= set(metrics)
