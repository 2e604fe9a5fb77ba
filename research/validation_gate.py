"""Research on the validation split: can a frame's own inputs tell the roadblock's challenging frames apart?

For every scenario roadblock, fits the per-frame gate (clap/train/gate.py) on the
validation split's train role and scores it on the held-out traversal (val role),
for several features: the frozen planner's pooled visual rows and suffix readout
at each block, and h(P_A) after a SupCon stage 1 read from the suffix rows or
from P_A's own rows (untrained P_A rows as the control). Test frames are never read.

Usage: python -m research.validation_gate --workdir demo_data [--stage1-epochs 50] [--seed 0]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
from datetime import datetime, timezone
from pathlib import Path


def balanced_accuracy(pred, truth) -> float:
    pred, truth = pred.bool(), truth.bool()
    tpr = (pred & truth).sum().item() / max(truth.sum().item(), 1)
    tnr = (~pred & ~truth).sum().item() / max((~truth).sum().item(), 1)
    return 0.5 * (tpr + tnr)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--workdir", type=Path, required=True)
    parser.add_argument("--stage1-epochs", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--lr", type=float, default=1e-3)
    args = parser.parse_args()

    import numpy as np
    import torch

    from clap.train.gate import fit_gate
    from research.engine import ResearchSettings, initial_p_a, stage1_features, train_p_a
    from research.validation_frames import validation_setup

    setup = validation_setup(args.workdir)
    model, planner, roadblocks = setup.model, setup.planner, setup.roadblocks
    base = ResearchSettings(stage1_epochs=args.stage1_epochs, seed=args.seed, lr=args.lr)
    print(f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.node()}, {os.cpu_count()} cores; planner "
          f"{planner.backbone_hash}; stage 1 {args.stage1_epochs} epochs, lr {args.lr}, seed {args.seed}; "
          "gate fitted on train role, balanced accuracy on the held-out traversal (val role)")
    scores: dict[str, list[float]] = {}
    for rb in roadblocks:
        train, val = setup.inputs(rb)
        if val.challenging.all() or not val.challenging.any():
            print(f"{rb}: validation traversal has one class only; skipped")
            continue
        feats: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        for k in range(model.n_layers):
            feats[f"visual_b{k}"] = (train.cache.visual[k], val.cache.visual[k])
            with torch.no_grad():
                run_t = model.run(train.emb, [], layer=k, cache=train.cache)
                run_v = model.run(val.emb, [], layer=k, cache=val.cache)
            feats[f"frozen_suffix_b{k}"] = (run_t.readout, run_v.readout)
        for readout in ("suffix", "prompt_rows"):
            # each arm's stage 1 starts from its control's P_A (the same seed)
            s = dataclasses.replace(base, stage1_readout=readout)
            p_rand = initial_p_a(model, train, s, args.seed)
            feats[f"untrained_P_A_{readout}"] = (stage1_features(model, train, p_rand, s),
                                                 stage1_features(model, val, p_rand, s))
            p_a, _ = train_p_a(model, train, s, args.seed)
            feats[f"stage1_{readout}"] = (stage1_features(model, train, p_a, s), stage1_features(model, val, p_a, s))
        row = []
        for name, (ft, fv) in feats.items():
            gate = fit_gate(ft, train.challenging, name)
            acc = balanced_accuracy(gate.accept(fv), val.challenging)
            train_acc = balanced_accuracy(gate.accept(ft), train.challenging)
            scores.setdefault(name, []).append(acc)
            row.append(f"{name} {acc:.2f} (train {train_acc:.2f})")
        print(f"{rb} ({len(train)} train / {len(val)} val frames, {val.challenging.float().mean():.0%} hard): "
              + "; ".join(row), flush=True)
    print("\n| feature | mean balanced accuracy on val | per roadblock |")
    print("|---|---|---|")
    for name, v in scores.items():
        print(f"| {name} | {np.mean(v):.3f} | {' '.join(f'{x:.2f}' for x in v)} |")


if __name__ == "__main__":
    main()
