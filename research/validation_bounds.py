"""How far can a prompt move this planner at all? Bounds on the validation split, never the test split.

For every roadblock, on its held-out validation traversal:
- ``gated``: the method as shipped (its own gate decides which frames get the prompts);
- ``oracle gate``: the same prompts on exactly the hard frames (the label decides; a bound on what a better gate buys);
- ``fit on val``: a soft prompt trained on the validation frames themselves (L_plan on their hard frames, the
  soft-prompt settings of `soft_prompt_gated` without the gate, ``--fit-epochs`` epochs) and scored on the same
  frames. That is no method, since it trains on what it scores; it shows how far this optimiser gets a constant
  prompt of this size on these frames when generalisation is not asked of it (an empirical ceiling, not a proof).

Usage: python -m research.validation_bounds --workdir demo_data [--methods clap,soft_prompt_gated] [--fit-epochs 300]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
from datetime import datetime, timezone
from pathlib import Path


def _one_roadblock(args):
    import numpy as np
    import torch

    torch.set_num_threads(1)
    from clap.catalog import Catalog
    from clap.evaluate.predict import predict_frames
    from clap.methods.registry import METHODS
    from clap.partition.frames import load_frames
    from clap.planner.loading import load_backbone
    from clap.train.batching import prepare
    from research.engine import ResearchSettings, train_variant

    catalog_root, planner, rb, methods, fit_epochs, pv, vv = args
    catalog = Catalog(catalog_root)
    model = load_backbone(catalog, planner)
    base = ResearchSettings()

    def inputs_of(frames):
        idx = np.arange(len(frames))
        challenging, codes = frames.torch_labels(idx)
        return prepare(model, model.inputs(frames.data, idx), frames.data.future, challenging, codes)

    train = load_frames(catalog, model.cameras, pv, [rb], "train", "validation", vv)
    val = load_frames(catalog, model.cameras, pv, [rb], "eval", "validation", vv)
    hard, normal = val.challenging, ~val.challenging
    out = {"n_hard": int(hard.sum()), "n_normal": int(normal.sum())}
    frozen = predict_frames(model, val.data, None, base.layer).ade
    out["frozen"] = (frozen[hard].mean(), frozen[normal].mean() if normal.any() else np.nan)
    train_inputs = inputs_of(train)
    for method in methods:
        spec = METHODS[method]
        settings = spec.settings(base)
        pair = train_variant(model, train_inputs, settings, spec.recipe)
        gated = predict_frames(model, val.data, pair, settings.layer).ade
        always = predict_frames(model, val.data, dataclasses.replace(pair, gate=None), settings.layer).ade
        oracle = np.where(hard, always, frozen)
        out[f"{method} gated"] = (gated[hard].mean(), gated[normal].mean() if normal.any() else np.nan)
        out[f"{method} oracle gate"] = (oracle[hard].mean(), oracle[normal].mean() if normal.any() else np.nan)
    fit_settings = dataclasses.replace(METHODS["soft_prompt_gated"].settings(base), gate=None, stage1_epochs=0,
                                       stage2_epochs=fit_epochs)
    fit = train_variant(model, inputs_of(val), fit_settings, "soft_prompt")
    fitted = predict_frames(model, val.data, fit, base.layer).ade
    out["fit on val (always on)"] = (fitted[hard].mean(), fitted[normal].mean() if normal.any() else np.nan)
    out["fit on val, oracle gate"] = (fitted[hard].mean(), frozen[normal].mean() if normal.any() else np.nan)
    out["fit plan loss first/last"] = (fit.losses["plan"][0], fit.losses["plan"][-1])
    return rb, out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--workdir", type=Path, required=True)
    parser.add_argument("--methods", default="clap,soft_prompt_gated")
    parser.add_argument("--fit-epochs", type=int, default=300)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()

    from research.validation_frames import per_roadblock
    from research.validation_frames import pooled as pooled_over

    methods = [m for m in args.methods.split(",") if m]
    setup, results, n_h, n_n, wall = per_roadblock(args.workdir, _one_roadblock, (methods, args.fit_epochs),
                                                   args.workers)
    planner, roadblocks = setup.planner, setup.roadblocks
    rows = [k for k in results[roadblocks[0]] if k not in ("n_hard", "n_normal", "fit plan loss first/last")]

    def pooled(key, j, counts):
        return pooled_over(results, roadblocks, key, j, counts)

    f_h, f_n = pooled("frozen", 0, n_h), pooled("frozen", 1, n_n)
    print(f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.node()}, {os.cpu_count()} cores; planner "
          f"{planner.backbone_hash}; validation split, {sum(n_h.values())} hard + {sum(n_n.values())} normal frames of "
          f"{len(roadblocks)} roadblocks; fit {args.fit_epochs} epochs; {wall:.0f} s\n")
    print("| arm | hard ADE | normal ADE | hard vs frozen | normal vs frozen |")
    print("|---|---|---|---|---|")
    for key in rows:
        h, n = pooled(key, 0, n_h), pooled(key, 1, n_n)
        print(f"| {key} | {h:.3f} | {n:.3f} | {h / f_h:.2f}x | {n / f_n:.2f}x |")
    print("\nper roadblock, hard vs frozen:")
    for rb in roadblocks:
        r = results[rb]
        cells = ", ".join(f"{k} {r[k][0] / r['frozen'][0]:.2f}" for k in rows if k != "frozen")
        first, last = r["fit plan loss first/last"]
        print(f"  {rb} ({n_h[rb]} hard, frozen {r['frozen'][0]:.2f}; fit L_plan {first:.2f} -> {last:.2f}): {cells}")


if __name__ == "__main__":
    main()
