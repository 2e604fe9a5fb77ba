"""First cut of the CLAP table: per scenario roadblock, train prompts on trainval, evaluate on test.

Partition: the world's oracle labels (source `oracle`). Methods: frozen and any of
clap.train.methods.METHODS, with ClapSettings() (the paper's recipe) unless
overridden. Prints per-roadblock rows and the overall hard / normal ADE@4s.
This is the library path only; the cached flows, the remaining baselines
(notice, merged) and the report come with the CLAP issue.

Usage: python benchmarks/clap_table.py --workdir demo_data [--methods clap_paper,soft_prompt] [--seeds 0]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from datetime import datetime, timezone
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--workdir", type=Path, required=True, help="a `clap demo` work folder (world/ and catalog/)")
    parser.add_argument("--methods", default="clap_paper,clap_paper_no_stage1,clap_paper_random_dir,soft_prompt")
    parser.add_argument("--seeds", default="0")
    args = parser.parse_args()

    import numpy as np
    import pandas as pd
    import torch

    from clap.catalog import Catalog
    from clap.planner.artifacts import latest_planner, load_planner
    from clap.planner.data import load_split
    from clap.train.methods import apply_prompts, train_method
    from clap.train.settings import ClapSettings
    from clap.train.stages import prepare

    catalog = Catalog(args.workdir / "catalog")
    ref = latest_planner(catalog)
    model = load_planner(catalog, ref)
    oracle = pd.read_parquet(args.workdir / "world" / "oracle" / "labels.parquet").set_index("token")
    roadblocks = sorted(set(oracle.loc[oracle.scenario != "ordinary", "roadblock_id"]))
    trainval = load_split(catalog, "trainval", ref.config, roadblocks=set(roadblocks), show_progress=False)
    test = load_split(catalog, "test", ref.config, roadblocks=set(roadblocks), show_progress=False)
    methods = [m for m in args.methods.split(",") if m]
    seeds = [int(s) for s in args.seeds.split(",")]
    errors = {m: {"hard": [], "normal": []} for m in ["frozen", *methods]}
    seconds = {m: [] for m in methods}
    print(f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.node()}, {os.cpu_count()} cores; "
          f"planner {ref.backbone_hash}; seeds {seeds}")
    print("| roadblock | " + " | ".join(f"{m} hard / normal" for m in ["frozen", *methods]) + " |")
    print("|---" * (len(methods) + 2) + "|")
    for rb in roadblocks:
        tv_idx = [i for i, r in enumerate(trainval.roadblock_ids) if r == rb]
        te_idx = [i for i, r in enumerate(test.roadblock_ids) if r == rb]
        labels_tv = oracle.loc[[trainval.tokens[i] for i in tv_idx]]
        codes = torch.tensor(pd.factorize(labels_tv.fine_label.fillna("normal"))[0])
        inputs = prepare(model, trainval.batch(np.array(tv_idx)), trainval.future[tv_idx],
                         torch.tensor(labels_tv.is_challenging.to_numpy()), codes)
        hard = oracle.loc[[test.tokens[i] for i in te_idx], "is_challenging"].to_numpy()
        gt = test.future[te_idx]
        cells = []
        for method in ["frozen", *methods]:
            per_seed = []
            for seed in (seeds if method != "frozen" else [0]):
                settings = ClapSettings(seed=seed)
                pair = None
                if method != "frozen":
                    pair = train_method(model, inputs, settings, method)
                    seconds[method].append(pair.seconds)
                pred = apply_prompts(model, test.batch(np.array(te_idx)), pair, settings)
                ade = torch.linalg.norm(pred[..., :2] - gt[..., :2], dim=-1).mean(-1).numpy()
                per_seed.append(ade)
            ade = np.mean(per_seed, axis=0)
            errors[method]["hard"].append(ade[hard])
            errors[method]["normal"].append(ade[~hard])
            cells.append(f"{ade[hard].mean():.3f} / {ade[~hard].mean():.3f}")
        print(f"| {rb} | " + " | ".join(cells) + " |", flush=True)
    frozen_hard = np.concatenate(errors["frozen"]["hard"]).mean()
    frozen_normal = np.concatenate(errors["frozen"]["normal"]).mean()
    print("\n| method | hard ADE@4s | normal ADE@4s | hard vs frozen | normal vs frozen | s per roadblock |")
    print("|---|---|---|---|---|---|")
    for method, e in errors.items():
        h, n = np.concatenate(e["hard"]).mean(), np.concatenate(e["normal"]).mean()
        secs = f"{np.mean(seconds[method]):.1f}" if method in seconds else "-"
        print(f"| {method} | {h:.3f} | {n:.3f} | {h / frozen_hard:.2f}x | {n / frozen_normal:.2f}x | {secs} |")


if __name__ == "__main__":
    main()
