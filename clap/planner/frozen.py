"""The frozen planner over the catalog: predict every sample of a split, and diagnose it as a target for CLAP.

Each function takes references (catalog, planner ref, settings) and writes one catalog commit, so the Prefect tasks
around them stay thin. Both read any backbone through ``clap.planner.loading``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.hashing import stable_hash
from clap.metrics import ade, constant_velocity, fde
from clap.navsim.ingest import nested_list_array
from clap.planner.artifacts import PlannerRef
from clap.planner.data import PlannerData, load_split, scene_words
from clap.planner.loading import load_backbone
from clap.planner.predict import predict
from clap.planner.pretrain import PlannerSettings, lineage_of
from clap.planner.probe import fit_probe, probe_predict
from clap.planner.reference import ReferencePlanner
from clap.planner.train import train


def _prediction_rows(data: PlannerData, traj: np.ndarray, split: str, backbone: str, method: str, seed: int) -> pa.Table:
    gt = data.future.numpy()
    return pa.table({
        "token": data.tokens, "split": [split] * len(data), "roadblock_id": data.roadblock_ids,
        "backbone_hash": [backbone] * len(data), "method": [method] * len(data), "seed": [seed] * len(data),
        "trajectory": nested_list_array(traj.astype(np.float64)),
        "ade": ade(traj, gt), "fde": fde(traj, gt),
    })


def predict_split(catalog: Catalog, ref: PlannerRef, split: str, code: str,
                  show_progress: bool | None = None) -> int:
    """Frozen-planner and constant-velocity predictions for every sample of ``split``; returns the version. When the
    split's newest predictions are already this planner's on these samples with this code, nothing is written."""
    samples = catalog.latest_commit_for("samples", {"split": split})
    key = stable_hash(ref.backbone_hash, samples.lineage.content_key or samples.version if samples else None, code,
                      length=32)
    previous = catalog.latest_commit_for("predictions", {"split": split})
    if previous is not None and previous.lineage is not None and previous.lineage.content_key == key:
        return previous.version
    model = load_backbone(catalog, ref)
    before = model.weights_hash()
    data = load_split(catalog, split, model.cameras, show_progress=show_progress)
    traj, _ = predict(model, data)
    if model.weights_hash() != before:
        raise RuntimeError("planner weights changed during inference")
    cv = constant_velocity(data.ego[:, 0].numpy())
    table = pa.concat_tables([_prediction_rows(data, traj, split, ref.backbone_hash, "frozen", 0),
                              _prediction_rows(data, cv, split, ref.backbone_hash, "constant_velocity", 0)])
    lineage = dataclasses.replace(
        lineage_of("tasks.frozen.predict", catalog, code, ref.backbone_hash, ("samples", "frames", "planners")),
        partition={"split": split}, content_key=key)
    return catalog.write_table("predictions", table, lineage, replace_where={"split": split})


def diagnose_planner(catalog: Catalog, ref: PlannerRef, oracle_path: str | Path, geofence: str | Path,
                     settings: PlannerSettings, code: str, show_progress: bool | None = None) -> dict:
    """The frozen planner as a target for CLAP, on the test frames of the scenario roadblocks (the oracle is read
    here, for evaluation only): the hard / normal gap, constant velocity, a roadblock probe on its visual rows and,
    for the reference planner, every weight fine-tuned on trainval as an upper bound (None for a VLM, whose
    weights this project never trains)."""
    oracle = pd.read_parquet(oracle_path).set_index("token")
    scenario_rbs = set(oracle.loc[oracle.scenario != "ordinary", "roadblock_id"])
    preds = catalog.read_table("predictions").to_pandas()
    preds = preds[(preds.split == "test") & (preds.backbone_hash == ref.backbone_hash)]
    if preds.empty:
        raise ClapError("no test predictions for this planner; run `clap planner predict --split test` first")
    preds = preds[preds.roadblock_id.isin(scenario_rbs)].join(oracle[["is_challenging", "phase"]], on="token")
    frozen, cv = preds[preds.method == "frozen"], preds[preds.method == "constant_velocity"]
    hard, normal = frozen[frozen.is_challenging], frozen[~frozen.is_challenging]
    metrics = {
        "n_hard": int(len(hard)), "n_normal": int(len(normal)),
        "hard_ade": float(hard.ade.mean()), "normal_ade": float(normal.ade.mean()),
        "normal_before_ade": float(normal[normal.phase == "before"].ade.mean()),
        "normal_after_ade": float(normal[normal.phase == "after"].ade.mean()),
        "cv_hard_ade": float(cv[cv.is_challenging].ade.mean()), "cv_normal_ade": float(cv[~cv.is_challenging].ade.mean()),
    }
    model = load_backbone(catalog, ref)
    trainval = load_split(catalog, "trainval", model.cameras, roadblocks=scenario_rbs, show_progress=show_progress)
    test = load_split(catalog, "test", model.cameras, roadblocks=scenario_rbs, show_progress=show_progress)
    _, f_train = predict(model, trainval)
    _, f_test = predict(model, test)
    probe = fit_probe(f_train, trainval.roadblock_ids)
    metrics["probe_accuracy"] = float(np.mean([a == b for a, b in zip(probe_predict(probe, f_test), test.roadblock_ids)]))
    metrics["hard_over_normal"] = metrics["hard_ade"] / metrics["normal_ade"]
    metrics.update(finetune_hard_ade=None, finetune_normal_ade=None, finetune_hard_reduction=None)
    if isinstance(model, ReferencePlanner):
        # upper bound: fine-tune every weight of a copy on trainval, evaluate on the same test frames
        tuned = copy.deepcopy(model)
        for p in tuned.parameters():
            p.requires_grad_(True)
        train(tuned, trainval, settings.finetune, scene_words(geofence), "fine-tune upper bound", show_progress)
        traj, _ = predict(tuned, test)
        a = ade(traj, test.future.numpy())
        challenging = oracle.loc[test.tokens, "is_challenging"].to_numpy()
        metrics["finetune_hard_ade"] = float(a[challenging].mean())
        metrics["finetune_normal_ade"] = float(a[~challenging].mean())
        metrics["finetune_hard_reduction"] = 1 - metrics["finetune_hard_ade"] / metrics["hard_ade"]
    lineage = lineage_of("tasks.frozen.diagnose", catalog, code, stable_hash(dataclasses.asdict(settings.finetune)),
                         ("predictions", "planners"), oracle=str(oracle_path))
    catalog.write_table("planner_diagnostics", pa.table({"backbone_hash": [ref.backbone_hash],
                                                         "metrics_json": [json.dumps(metrics, sort_keys=True)]}),
                        lineage, mode="append")
    return metrics
