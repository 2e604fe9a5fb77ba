"""What does adapting the whole planner buy? A bound for prompt methods on the validation split, never the test split.

For every roadblock, a copy of the frozen planner has *all* its weights trained (Adam, L_plan = ADE on every training
frame of the train role, hard and normal) and is scored on the held-out validation traversal. No prompt method can
change the planner more than that, so what full fine-tuning gets on the held-out hard frames, with the same data, is
a practical ceiling for the prompts (an empirical one for this optimiser and budget, not a proof). ``fit on val``
arms train on the validation frames themselves and are scored on them: no method, but they show how much of the
hard frames' error this planner can fit at all when no generalisation is asked of it.

Usage: python -m research.validation_finetune --workdir demo_data [--lrs 3e-4,1e-3] [--epochs 100] [--seed 0]
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
from datetime import datetime, timezone
from pathlib import Path


def _fine_tune(model, data, epochs: int, lr: float, seed: int, score, batch_size: int = 8) -> dict:
    """Train a copy of ``model``, every weight, on L_plan (mean xy displacement) over every frame of ``data``;
    ``score(model)`` after a quarter, half and all of the epochs, keyed by epoch."""
    import torch

    tuned = copy.deepcopy(model).train()
    for p in tuned.parameters():
        p.requires_grad_(True)
    opt = torch.optim.Adam(tuned.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(seed)
    n = len(data.future)
    checkpoints, scores = {max(1, epochs // 4), max(1, epochs // 2), epochs}, {}
    for epoch in range(1, epochs + 1):
        for idx in torch.randperm(n, generator=gen).split(batch_size):
            pred = tuned.run(tuned.embed(tuned.inputs(data, idx.numpy()))).trajectory
            loss = torch.linalg.norm(pred[..., :2] - data.future[idx, :, :2], dim=-1).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        if epoch in checkpoints:
            scores[epoch] = score(tuned.eval())
            tuned.train()
    return scores


def _one_roadblock(args):
    import numpy as np
    import torch

    torch.set_num_threads(1)
    from clap.catalog import Catalog
    from clap.evaluate.predict import predict_frames
    from clap.methods.settings import ClapSettings
    from clap.partition.frames import load_frames
    from clap.planner.loading import load_backbone

    catalog_root, planner, rb, lrs, epochs, fit_epochs, seed, pv, vv = args
    catalog = Catalog(catalog_root)
    model = load_backbone(catalog, planner)
    layer = ClapSettings().layer
    train = load_frames(catalog, model.cameras, pv, [rb], "train", "validation", vv)
    val = load_frames(catalog, model.cameras, pv, [rb], "eval", "validation", vv)
    hard = val.challenging
    normal = ~hard

    def scored(m):
        ade = predict_frames(m, val.data, None, layer).ade
        return ade[hard].mean(), ade[normal].mean() if normal.any() else np.nan

    out = {"n_hard": int(hard.sum()), "n_normal": int(normal.sum()), "frozen": scored(model)}
    for lr in lrs:
        for epoch, score in _fine_tune(model, train.data, epochs, lr, seed, scored).items():
            out[f"fine-tune on train, lr {lr:g}, {epoch} epochs"] = score
    for lr in lrs:
        for epoch, score in _fine_tune(model, val.data, fit_epochs, lr, seed, scored).items():
            out[f"fit on val, lr {lr:g}, {epoch} epochs"] = score
    return rb, out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--workdir", type=Path, required=True)
    parser.add_argument("--lrs", default="3e-4,1e-3")
    parser.add_argument("--epochs", type=int, default=100)
    parser.add_argument("--fit-epochs", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()

    from research.validation_frames import per_roadblock
    from research.validation_frames import pooled as pooled_over

    lrs = [float(x) for x in args.lrs.split(",") if x]
    setup, results, n_h, n_n, wall = per_roadblock(args.workdir, _one_roadblock,
                                                   (lrs, args.epochs, args.fit_epochs, args.seed), args.workers)
    planner, roadblocks = setup.planner, setup.roadblocks
    arms = [k for k in results[roadblocks[0]] if k not in ("n_hard", "n_normal")]

    def pooled(key, j, counts):
        return pooled_over(results, roadblocks, key, j, counts)

    f_h, f_n = pooled("frozen", 0, n_h), pooled("frozen", 1, n_n)
    # the roadblock with the largest share of the frozen planner's normal-frame error can carry the normal column
    heavy = max(roadblocks, key=lambda rb: results[rb]["frozen"][1] * n_n[rb] if n_n[rb] else 0.0)
    n_rest = {rb: (0 if rb == heavy else c) for rb, c in n_n.items()}
    f_rest = pooled("frozen", 1, n_rest)
    print(f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.node()}, {os.cpu_count()} cores; planner "
          f"{planner.backbone_hash}; validation split, {sum(n_h.values())} hard + {sum(n_n.values())} normal frames of "
          f"{len(roadblocks)} roadblocks; {args.epochs} epochs on train, {args.fit_epochs} on val; seed {args.seed}; "
          f"{wall:.0f} s\n")
    print(f"| arm | hard ADE | normal ADE | hard vs frozen | normal vs frozen | normal without {heavy} vs frozen |")
    print("|---|---|---|---|---|---|")
    for key in arms:
        h, n, rest = pooled(key, 0, n_h), pooled(key, 1, n_n), pooled(key, 1, n_rest)
        print(f"| {key} | {h:.3f} | {n:.3f} | {h / f_h:.2f}x | {n / f_n:.2f}x | {rest / f_rest:.2f}x |")
    print("\nper roadblock, hard / normal vs frozen:")
    for rb in roadblocks:
        r, (fh, fn) = results[rb], results[rb]["frozen"]
        cells = ", ".join(f"{k} {r[k][0] / fh:.2f}/{r[k][1] / fn:.2f}" for k in arms if k != "frozen")
        print(f"  {rb} ({n_h[rb]} hard, frozen {fh:.2f}/{fn:.2f}): {cells}")


if __name__ == "__main__":
    main()
