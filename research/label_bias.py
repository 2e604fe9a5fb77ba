"""How much do a labeler partition's test labels favour any method over the frozen planner? A control that is as
good as the frozen planner by construction, scored on the test split's hard and normal frames.

The control is a twin: the same reference planner pretrained on the same frames with another seed. Its mean error
equals the frozen planner's up to seed noise, but its error on any one frame is partly its own. A hard/normal
label that was kept because the frozen planner's error on that very frame was high (the paper's empirical
validation, run on the test split too) then flatters the twin on hard frames (regression to the mean); a label
that does not look at the score leaves it at 1.00x within the spread of its seeds. (Zero-mean noise added to the
frozen planner's own output would not show the bias: it keeps the frozen planner's error on every frame and only
adds to it, so it scores worse than 1.00x on any labels; docs/evaluation.md.)

Per world: generate, ingest, pretrain the frozen planner (seed 0) and the twins, predict, label trainval and test
with the kinematic labeler (offline, free), build the partition two ways from the same segments: ``validated``
(the test split's labels pass validation against the frozen planner's ADE, as before issue 28) and ``unbiased``
(they do not; the default now). Prints each twin's ADE on the test split's hard and normal frames over the frozen
planner's, per label set, and the oracle's labels for reference.

Usage: python -m research.label_bias --workdir DIR --worlds 301,302,303 [--preset intro] [--twins 1,2]
"""

from __future__ import annotations

import argparse
import json
import platform
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pandas as pd


def _ratios(ade: dict[str, pd.Series], partition: pd.DataFrame) -> dict[str, dict[str, float]]:
    """{twin: {hard, normal}}: the twin's mean ADE over the frozen planner's on the labelled test frames."""
    test = partition[partition.split == "test"]
    out = {}
    base = ade["frozen"]
    for name, series in ade.items():
        if name == "frozen":
            continue
        row = {}
        for subset, mask in (("hard", test.is_challenging), ("normal", ~test.is_challenging)):
            tokens = [t for t in test.token[mask] if t in base.index and t in series.index]
            row[subset] = float(series[tokens].mean() / base[tokens].mean()) if tokens else float("nan")
            row[f"n_{subset}"] = len(tokens)
        out[name] = row
    return out


def run_world(workdir: Path, preset: str, seed: int, twins: list[int]) -> dict:
    from clap.catalog import Catalog
    from clap.labeling.labelers import LabelerSpec
    from clap.navsim.settings import IngestSettings
    from clap.partition.build import label_partition_from_catalog
    from clap.partition.settings import PartitionSettings
    from clap.planner.pretrain import PlannerSettings
    from clap.planner.train import TrainSettings
    from clap.sim.presets import preset as preset_of
    from clap.sim.world import SPLITS
    from flows.ingest import ingest_flow
    from flows.label import label_flow
    from flows.planner import predict_flow, pretrain_flow
    from flows.world import world_flow

    root = workdir / f"{preset}-{seed}"
    world = world_flow(preset_of(preset), seed, str(root / "world"))
    catalog = str(root / "catalog")
    geofence = str(Path(world) / "maps" / "roadblocks.geojson")
    for split in SPLITS:
        ingest_flow(world, IngestSettings(split=split, strategy="geofence", geofence=geofence), catalog,
                    show_progress=False)
    cat = Catalog(catalog)
    planners, ade = {}, {}
    # a split's predictions hold one planner's rows at a time: each twin's are read before the next predicts, and
    # the frozen planner predicts last, so the labeler's triage and the partition read its errors
    for k in [*twins, 0]:
        planners[k] = pretrain_flow(catalog, geofence, PlannerSettings(pretrain=TrainSettings(seed=k)))
        predict_flow(catalog, planners[k], ("trainval", "test"))
        pred = cat.read_table("predictions", columns=["token", "split", "method", "backbone_hash", "ade"]).to_pandas()
        pred = pred[(pred.split == "test") & (pred.method == "frozen") & (pred.backbone_hash == planners[k].backbone_hash)]
        ade["frozen" if k == 0 else f"twin{k}"] = pred.set_index("token").ade
    frozen = planners[0]
    label_flow(catalog, LabelerSpec("kinematic"), frozen.backbone_hash, ("trainval", "test"), geofence,
               show_progress=False)
    labels = {
        "validated": label_partition_from_catalog(cat, "kinematic", frozen.backbone_hash,
                                                  PartitionSettings(validate_test=True)).partition.to_pandas(),
        "unbiased": label_partition_from_catalog(cat, "kinematic", frozen.backbone_hash,
                                                 PartitionSettings()).partition.to_pandas(),
    }
    oracle = pd.read_parquet(Path(world) / "oracle" / "labels.parquet")
    labels["oracle"] = oracle[oracle.roadblock_id.notna()][["token", "split", "is_challenging"]]
    return {"world": f"{preset} {seed}", "planners": {str(k): p.backbone_hash for k, p in planners.items()},
            "ratios": {name: _ratios(ade, part) for name, part in labels.items()}}


def main(argv: list[str] | None = None) -> None:
    from benchmarks.partition_pipeline import quiet_prefect_env

    quiet_prefect_env()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", type=Path, required=True)
    parser.add_argument("--worlds", default="301,302,303")
    parser.add_argument("--preset", default="intro")
    parser.add_argument("--twins", default="1,2")
    args = parser.parse_args(argv)
    twins = [int(t) for t in args.twins.split(",")]
    results = []
    for seed in (int(s) for s in args.worlds.split(",")):
        r = run_world(args.workdir, args.preset, seed, twins)
        results.append(r)
        for name, per_twin in r["ratios"].items():
            hard = [v["hard"] for v in per_twin.values()]
            normal = [v["normal"] for v in per_twin.values()]
            n = next(iter(per_twin.values()))
            print(f"{r['world']} {name:9s} twin/frozen hard {np.mean(hard):.3f} ({', '.join(f'{h:.3f}' for h in hard)}; "
                  f"{n['n_hard']} frames)  normal {np.mean(normal):.3f} ({', '.join(f'{x:.3f}' for x in normal)}; "
                  f"{n['n_normal']} frames)", flush=True)
    doc = {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "machine": platform.processor(),
           "preset": args.preset, "results": results}
    (args.workdir / "label_bias.json").write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
