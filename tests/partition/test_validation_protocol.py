"""The validation protocol end to end, through the CLAP flow: each roadblock's trainval frames split once into a
train role and a held-out traversal, the two disjoint, the val rows written, and no test frame ever read (the test
split's camera files are removed first, so a read of any of them would fail the run)."""

from __future__ import annotations

import dataclasses
import shutil

import pytest

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.methods.settings import ClapSettings
from clap.planner.pretrain import PlannerSettings, pretrain_planner
from clap.planner.train import TrainSettings
from clap.sim.presets import preset
from tests.fakes.planners import ingested_world

# the tiny world with two trainval traversals of each roadblock, so one can be held out
TWO_TRAVERSALS = dataclasses.replace(preset("tiny"), name="tiny2", trainval_traversals=2)

pytestmark = [pytest.mark.usefixtures("prefect_harness"), pytest.mark.slow]


def test_the_validation_protocol_trains_on_the_train_role_and_scores_the_held_out_traversal(tmp_path):
    from flows.train import clap_flow

    world, root = ingested_world(tmp_path, TWO_TRAVERSALS)
    catalog = Catalog(root)
    planner = pretrain_planner(catalog, world / "maps" / "roadblocks.geojson",
                               PlannerSettings(pretrain=TrainSettings(epochs=1)), "tests", show_progress=False)
    shutil.rmtree(world / "sensor_blobs" / "test")  # any read of a test frame now fails the job that reads it
    run = clap_flow(str(root), planner, str(world / "oracle" / "labels.parquet"),
                    str(world / "maps" / "roadblocks.geojson"), ("frozen", "clap"), (0,),
                    ClapSettings(m=3, n=2, stage1_epochs=1, stage2_epochs=1), protocol="validation",
                    show_progress=False)
    assert run.trained == len(run.job_states) > 0

    roles = catalog.read_table("validation_split").to_pandas()
    samples = catalog.read_table("samples").to_pandas().set_index("token")
    partition = catalog.read_table("partition").to_pandas().set_index("token")
    assert set(samples.loc[roles.token, "split"]) == {"trainval"}  # the split is carved from trainval only
    for rb, frames in roles.groupby("roadblock_id"):
        train, val = set(frames.token[frames.role == "train"]), set(frames.token[frames.role == "val"])
        assert train and val and not train & val
        # a whole traversal is held out: no drive has frames in both roles
        assert not set(samples.loc[list(train), "log_name"]) & set(samples.loc[list(val), "log_name"])

    ev = catalog.read_table("evaluation").to_pandas()
    assert set(ev.split) == {"val"} and set(ev.method) == {"frozen", "clap"}
    prompts = catalog.read_table("prompts").to_pandas()
    assert set(prompts.protocol) == {"validation"}
    # every val frame of each roadblock is scored, and nothing else: the hard / normal counts are the val role's
    val = roles[roles.role == "val"].join(partition.is_challenging, on="token")
    for (rb, subset), rows in ev[(ev.method == "clap") & ev.subset.isin(["hard", "normal"])].groupby(
            ["roadblock_id", "subset"]):
        want = val[(val.roadblock_id == rb) & (val.is_challenging == (subset == "hard"))]
        assert int(rows.n_frames.iloc[0]) == len(want), (rb, subset)
    # the jobs trained on the train role only: as many frames as that role holds
    trained = roles[roles.role == "train"].groupby("roadblock_id").size()
    for row in prompts.itertuples():
        assert row.n_train_frames == trained[row.roadblock_id]


def test_a_world_without_a_second_traversal_cannot_be_validated_and_says_so(tmp_path):
    from flows.train import clap_flow

    world, root = ingested_world(tmp_path)  # the tiny preset drives each roadblock once in trainval
    planner = pretrain_planner(Catalog(root), world / "maps" / "roadblocks.geojson",
                               PlannerSettings(pretrain=TrainSettings(epochs=1)), "tests", show_progress=False)
    with pytest.raises(ClapError, match="held-out traversal"):
        clap_flow(str(root), planner, str(world / "oracle" / "labels.parquet"),
                  str(world / "maps" / "roadblocks.geojson"), ("frozen",), (0,), protocol="validation",
                  show_progress=False)


def test_clap_on_a_roadblock_without_normal_training_frames_is_refused_naming_it(tmp_path):
    import pandas as pd

    from clap.jobs.run import PromptJob, run_job
    from clap.partition.frames import read_partition, roadblocks_of
    from clap.partition.oracle import write_oracle_partition

    world, root = ingested_world(tmp_path)
    catalog = Catalog(root)
    planner = pretrain_planner(catalog, world / "maps" / "roadblocks.geojson",
                               PlannerSettings(pretrain=TrainSettings(epochs=1)), "tests", show_progress=False)
    labels = pd.read_parquet(world / "oracle" / "labels.parquet")
    rb = roadblocks_of(read_partition(catalog, write_oracle_partition(catalog, world / "oracle" / "labels.parquet",
                                                                      "tests")))[0]
    labels.loc[labels.roadblock_id == rb, "is_challenging"] = True  # every frame of one roadblock challenging
    labels.to_parquet(tmp_path / "all_hard.parquet")
    pv = write_oracle_partition(catalog, tmp_path / "all_hard.parquet", "tests")
    roadblocks = roadblocks_of(read_partition(catalog, pv))
    settings = ClapSettings(m=3, n=2, stage1_epochs=1, stage2_epochs=1)
    with pytest.raises(ClapError, match=rf"training frames of {rb} \(test protocol\) are \d+ challenging and 0 "
                                        r"normal; clap contrasts the two to fit d\*, so it needs both"):
        run_job(catalog, planner, PromptJob(rb, "clap", 0, "test"), settings, pv, None, roadblocks, {})
    with pytest.raises(ClapError, match=r"soft_prompt_gated contrasts the two to fit its gate, so it needs both"):
        run_job(catalog, planner, PromptJob(rb, "soft_prompt_gated", 0, "test"), settings, pv, None, roadblocks, {})
    # the soft prompt has no d*: it trains there
    assert run_job(catalog, planner, PromptJob(rb, "soft_prompt", 0, "test"), settings, pv, None, roadblocks,
                   {}).n_train_frames > 0
