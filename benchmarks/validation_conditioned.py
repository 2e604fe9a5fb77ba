"""Can a frame-conditioned prompt go where a constant one cannot? A probe on the validation split, never the test split.

Per roadblock: a 100-row prompt trained on the train role (L_plan on its hard frames, or with an ``_all`` suffix on
every frame; Adam lr 1e-2, batch 8, rows from N(0, 0.1^2), ``EPOCHS`` epochs) and scored on the held-out traversal
with the prompt on every frame of the kind scored (hard frames: an oracle gate; normal frames: the prompt on them).
Variants, all starting from the constant prompt:
- ``const``: the constant prompt;
- ``shared``: plus one offset for all rows, an MLP (d -> 32 -> d, output layer at zero) of the frame's
  standardised visual-row mean at block 0;
- ``rows``/``rows8``: plus an offset per row from an MLP (d -> 32 or 8 -> rows * d);
- ``basisK``: plus a mixture of K basis prompts weighted linearly by that feature (what ``prompt_mixture`` trains).

Usage: python benchmarks/validation_conditioned.py --workdir demo_data --variants const,basis4,rows --seeds 0 --epochs 150
"""

from __future__ import annotations

import argparse
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def _one(args):
    import torch

    torch.set_num_threads(1)
    from validation_frames import validation_setup

    from clap.train.stages import _ade

    workdir, rb, variant, seed, epochs = args
    train_all = variant.endswith("_all")
    variant = variant.removesuffix("_all")
    setup = validation_setup(Path(workdir))
    model = setup.model
    tr, va = setup.inputs(rb)
    g = torch.Generator().manual_seed(seed)
    d, rows = model.d_model, 100
    prompt = torch.nn.Parameter(torch.randn(1, rows, d, generator=g) * 0.1)
    params = [prompt]
    if variant.startswith("basis"):
        k = int(variant[5:])
        w_a = torch.nn.Parameter(torch.zeros(d, k))
        basis = torch.nn.Parameter(torch.randn(k, rows * d, generator=g) * 0.1)
        params += [w_a, basis]
    elif variant != "const":
        hidden = 8 if variant == "rows8" else 32
        w1 = torch.nn.Parameter(torch.randn(d, hidden, generator=g) / d ** 0.5)
        w2 = torch.nn.Parameter(torch.zeros(hidden, d if variant == "shared" else rows * d))
        params += [w1, w2]
    mu, sd = tr.cache.visual[0].mean(0), tr.cache.visual[0].std(0).clamp_min(1e-6)

    def rows_for(cache, b):
        if variant == "const":
            return prompt
        z = (cache.visual[0] - mu) / sd
        offset = (z @ w_a) @ basis if variant.startswith("basis") else torch.relu(z @ w1) @ w2
        return prompt + offset.view(b, -1, d)

    opt = torch.optim.Adam(params, lr=1e-2)
    frames = torch.arange(len(tr)) if train_all else torch.nonzero(tr.challenging).flatten()
    for _ in range(epochs):
        order = frames[torch.randperm(len(frames), generator=g)]
        for i in range(0, len(order), 8):
            idx = order[i:i + 8]
            emb, cache = tr.take(idx)
            loss = _ade(model.run(emb, [rows_for(cache, len(idx))], cache=cache).trajectory, tr.future[idx]).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    out = {}
    with torch.no_grad():
        for name, inputs in (("train", tr), ("val", va)):
            for kind, sel in (("hard", inputs.challenging), ("normal", ~inputs.challenging)):
                idx = torch.nonzero(sel).flatten()
                if not len(idx):
                    out[(name, kind)] = (0.0, 0.0)
                    continue
                emb, cache = inputs.take(idx)
                a = _ade(model.run(emb, [rows_for(cache, len(idx))], cache=cache).trajectory, inputs.future[idx])
                f = _ade(model.run(emb, [], cache=cache).trajectory, inputs.future[idx])
                out[(name, kind)] = (a.sum().item(), f.sum().item())
    return rb, variant + ("_all" if train_all else ""), seed, out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--workdir", type=Path, required=True)
    parser.add_argument("--variants", default="const,basis4")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--epochs", type=int, default=150)
    args = parser.parse_args()
    from validation_frames import validation_setup

    setup = validation_setup(args.workdir)
    variants, seeds = args.variants.split(","), [int(s) for s in args.seeds.split(",")]
    work = [(str(args.workdir), rb, v, s, args.epochs) for v in variants for s in seeds for rb in setup.roadblocks]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        results = list(pool.map(_one, work))
    print(setup.header(f"validation split, {args.epochs} epochs, {time.perf_counter() - t0:.0f} s") + "\n")
    print("| variant | seed | train hard | val hard | train normal | val normal |")
    print("|---|---|---|---|---|---|")
    for v in variants:
        for s in seeds:
            rows = [r[3] for r in results if r[1] == v and r[2] == s]
            cells = []
            for key in (("train", "hard"), ("val", "hard"), ("train", "normal"), ("val", "normal")):
                a, f = sum(r[key][0] for r in rows), sum(r[key][1] for r in rows)
                cells.append(f"{a / f:.3f}x")
            print(f"| {v} | {s} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
