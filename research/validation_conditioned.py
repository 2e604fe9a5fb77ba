"""Can a frame-conditioned prompt go where a constant one cannot? A probe on the validation split, never the test split.

Per roadblock: a 100-row prompt trained on the train role (L_plan on its hard frames, or with an ``_all`` suffix on
every frame; Adam lr 1e-2, batch 8, rows from N(0, 0.1^2), ``EPOCHS`` epochs) and scored on the held-out traversal
with the prompt on every frame of the kind scored (hard frames: an oracle gate; normal frames: the prompt on them).
Variants, all starting from the constant prompt:
- ``const``: the constant prompt;
- ``shared``: plus one offset for all rows, an MLP (d -> 32 -> d, output layer at zero) of the frame's
  standardised visual-row mean at block 0;
- ``rows``/``rows8``: plus an offset per row from an MLP (d -> 32 or 8 -> rows * d);
- ``basisK``: plus a mixture of K basis prompts weighted linearly by that feature (what ``prompt_mixture`` trains);
- a ``deep`` prefix (``deepconst``, ``deepbasisK``): the prompt, and the basis prompts, have rows of their own at the
  input of every block (prefix tuning), not only at block 0's;
- ``free``: plus an offset of its own for every training frame (no feature at all), trained with sparse Adam: how
  far a prompt of this shape free to differ in every frame fits the frames it has seen, with the same budget. It
  has no value for a frame it has not seen, so its held-out columns are the shared rows alone;
- a ``cams`` suffix: the feature also holds each camera's mean patch embedding at the input, so the weights can see
  which camera (and so which side) a change comes from; ``cols``: that, plus the front camera's patches pooled in
  four groups of columns (left to right); an ``att`` before them (``basis4att``, ``basis4attcols``): the feature
  also holds 4 attention poolings of the cameras' patch rows at the input, each with a learned query, trained with
  the rest, so the weights can look at a region instead of a fixed pooling.

Usage: python -m research.validation_conditioned --workdir demo_data --variants const,basis4,rows --seeds 0 --epochs 150
"""

from __future__ import annotations

import argparse
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path


def _one(args):
    import torch

    torch.set_num_threads(1)
    from clap.train.batching import trajectory_ade as _ade
    from research.validation_frames import validation_setup

    workdir, rb, variant, seed, epochs = args
    label = variant
    train_all = variant.endswith("_all")
    variant = variant.removesuffix("_all")
    cols = variant.endswith("cols")  # cams, with the front camera's patches also pooled in four column groups
    variant = variant.removesuffix("cols") + ("cams" if cols else "")
    cams = variant.endswith("cams")
    variant = variant.removesuffix("cams")
    att = variant.endswith("att")
    variant = variant.removesuffix("att")
    deep = variant.startswith("deep")
    variant = variant.removeprefix("deep")
    setup = validation_setup(Path(workdir))
    model = setup.model
    tr, va = setup.inputs(rb)
    g = torch.Generator().manual_seed(seed)
    d, rows = model.d_model, 100
    shape = (model.n_layers, rows, d) if deep else (rows, d)
    size = int(torch.tensor(shape).prod())
    prompt = torch.nn.Parameter(torch.randn(1, *shape, generator=g) * 0.1)
    params = [prompt]
    n_cams = 4  # CAM_F0 and the three side cameras, in the order the prefix holds their patches
    d_f = d * (1 + n_cams + (4 if cols else 0)) if cams else d
    n_att = 4 if att else 0
    if att:
        att_queries = torch.nn.Parameter(torch.randn(n_att, d, generator=g) * 0.02)
        params += [att_queries]
        patch_scale = tr.emb.prefix[:, 1:].float().std().item()
    if variant.startswith("basis"):
        k = int(variant[5:])
        w_a = torch.nn.Parameter(torch.zeros(d_f + n_att * d, k))
        basis = torch.nn.Parameter(torch.randn(k, size, generator=g) * 0.1)
        params += [w_a, basis]
    elif variant == "free":
        # sparse, so that a frame's offset moves only on the steps its frame is in (dense Adam would drift every
        # frame's offset along its stale momentum at every step)
        offsets = torch.nn.Embedding(len(tr), size, sparse=True)
        torch.nn.init.zeros_(offsets.weight)
    elif variant != "const":
        hidden = 8 if variant == "rows8" else 32
        w1 = torch.nn.Parameter(torch.randn(d_f, hidden, generator=g) / d_f ** 0.5)
        w2 = torch.nn.Parameter(torch.zeros(hidden, d if variant == "shared" else size))
        params += [w1, w2]

    def feature(emb, cache):
        if not cams:
            return cache.visual[0]
        cfg = model.cfg
        n_front = (cfg.front_hw[0] // cfg.patch) * (cfg.front_hw[1] // cfg.patch)
        side = emb.prefix[:, 1 + n_front:].view(len(emb.prefix), 3, -1, d).mean(dim=2)
        parts = [cache.visual[0], emb.prefix[:, 1:1 + n_front].mean(dim=1), side.flatten(1)]
        if cols:  # the front patches are row-major, (H / patch) x (W / patch)
            grid = emb.prefix[:, 1:1 + n_front].view(len(emb.prefix), cfg.front_hw[0] // cfg.patch, 4, -1, d)
            parts.append(grid.mean(dim=(1, 3)).flatten(1))
        return torch.cat(parts, dim=1)

    def pooled(emb):
        """(B, n_att * d) the learned attention poolings of the patch rows, on the patches' own scale."""
        patches = emb.prefix[:, 1:].float() / patch_scale
        weights = torch.softmax(patches @ att_queries.T / d ** 0.5, dim=1)  # (B, n_patches, n_att)
        return (weights.transpose(1, 2) @ patches).flatten(1)

    f_tr = feature(tr.emb, tr.cache)
    mu, sd = f_tr.mean(0), f_tr.std(0).clamp_min(1e-6)
    if att:  # the poolings move while training: they keep the patches' scale instead of a fixed standardisation
        mu, sd = torch.cat([mu, torch.zeros(n_att * d)]), torch.cat([sd, torch.ones(n_att * d)])

    def rows_for(emb, cache, b, train_idx=None):
        if variant == "const" or (variant == "free" and train_idx is None):
            return prompt
        if variant == "free":
            return prompt + offsets(train_idx).view(len(train_idx), *shape)
        f = feature(emb, cache)
        z = ((torch.cat([f, pooled(emb)], dim=1) if att else f) - mu) / sd
        offset = (z @ w_a) @ basis if variant.startswith("basis") else torch.relu(z @ w1) @ w2
        return prompt + offset.view(b, *shape) if variant != "shared" else prompt + offset.view(b, 1, d)

    opts = [torch.optim.Adam(params, lr=1e-2)]
    if variant == "free":
        opts.append(torch.optim.SparseAdam(list(offsets.parameters()), lr=1e-2))
    frames = torch.arange(len(tr)) if train_all else torch.nonzero(tr.challenging).flatten()
    for _ in range(epochs):
        order = frames[torch.randperm(len(frames), generator=g)]
        for i in range(0, len(order), 8):
            idx = order[i:i + 8]
            emb, cache = tr.take(idx)
            rows = rows_for(emb, cache, len(idx), idx)
            loss = _ade(model.run(emb, [rows], cache=cache).trajectory, tr.future[idx]).mean()
            for opt in opts:
                opt.zero_grad()
            loss.backward()
            for opt in opts:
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
                rows = rows_for(emb, cache, len(idx), idx if inputs is tr else None)
                a = _ade(model.run(emb, [rows], cache=cache).trajectory, inputs.future[idx])
                f = _ade(model.run(emb, [], cache=cache).trajectory, inputs.future[idx])
                out[(name, kind)] = (a.sum().item(), f.sum().item())
    return rb, label, seed, out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--workdir", type=Path, required=True)
    parser.add_argument("--variants", default="const,basis4")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--epochs", type=int, default=150)
    args = parser.parse_args()
    from research.validation_frames import validation_setup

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
