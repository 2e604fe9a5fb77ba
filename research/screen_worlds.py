"""Screen development worlds for where a prompt fails (issue 28): per world, on its validation split only,

- the frozen planner's hard / normal gap on the held-out traversal;
- `clap` (or any variants) at a short budget, per roadblock, through research/multiworld.py;
- every weight of the planner fine-tuned on the pooled train role of the scenario roadblocks (the demo's bound,
  ``PlannerSettings().finetune``), scored on the same held-out frames: how far the data lets a planner go there;
- the gap a prompt leaves: (prompt - bound) / (frozen - bound) on the hard frames, 0 = all of it closed.

Worlds come from research/worlds.py (built once, cached). Test frames are never read.

Usage: python -m research.screen_worlds --root DIR --worlds 301,...,310 [--variants clap_short] [--out F.jsonl]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from datetime import datetime, timezone
from pathlib import Path

from research.multiworld import run_round, weighted, world_inputs

SUBSETS = {"hard": ("hard",), "normal": ("normal",), "near": ("normal_before", "normal_after")}


def fine_tuned_rows(args):
    """The pooled fine-tune of one world on its validation train role: per-roadblock subset rows of the held-out
    traversal, as a prompt job reports them."""
    import copy

    import torch

    torch.set_num_threads(1)
    from clap.catalog import Catalog
    from clap.evaluate.subsets import subset_rows
    from clap.metrics import ade, fde
    from clap.partition.frames import concat_frames, load_frames
    from clap.planner.data import scene_words
    from clap.planner.loading import load_backbone
    from clap.planner.predict import predict
    from clap.planner.pretrain import PlannerSettings
    from clap.planner.train import train

    world, catalog_root, planner, pv, vv, roadblocks, geofence = args
    catalog = Catalog(catalog_root)
    model = load_backbone(catalog, planner)
    parts = [load_frames(catalog, model.cameras, pv, [rb], "train", "validation", vv) for rb in roadblocks]
    pooled = concat_frames(parts).data
    t0 = time.perf_counter()
    tuned = copy.deepcopy(model)
    for p in tuned.parameters():
        p.requires_grad_(True)
    train(tuned, pooled, PlannerSettings().finetune, scene_words(geofence), "fine-tune", False)
    seconds = time.perf_counter() - t0
    rows = []
    for rb in roadblocks:
        ev = load_frames(catalog, model.cameras, pv, [rb], "eval", "validation", vv)
        traj, _ = predict(tuned, ev.data)
        gt = ev.data.future.numpy()
        rows += subset_rows([rb] * len(ev), ade(traj, gt), fde(traj, gt), ev.challenging, ev.phase)
    return world, rows, seconds


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--worlds", required=True)
    parser.add_argument("--variants", default="clap_short")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="JSON lines: one record per world")
    args = parser.parse_args()
    from research.worlds import build_world, world_dir

    worlds = [int(w) for w in args.worlds.split(",")]
    names = [v for v in args.variants.split(",") if v]
    for w in worlds:
        build_world(args.root, w)
    t0 = time.perf_counter()
    outputs, roadblocks, _ = run_round(args.root, worlds, names, [0], args.workers)
    work = []
    for w in worlds:
        cat, planner, pv, vv, rbs = world_inputs(args.root, w)
        work.append((w, cat, planner, pv, vv, rbs, str(world_dir(args.root, w) / "world" / "maps" / "roadblocks.geojson")))
    with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        tuned = {w: (rows, s) for w, rows, s in pool.map(fine_tuned_rows, work)}
    wall = time.perf_counter() - t0

    def ratio(get, w, subsets):
        return get(w, subsets) / weighted(outputs, w, "frozen", roadblocks[w], 0, subsets)

    def bound_ade(w, subsets):
        rows = [r for r in tuned[w][0] if r.subset in subsets]
        n = sum(r.n_frames for r in rows)
        return sum(r.ade * r.n_frames for r in rows) / n if n else float("nan")

    print(f"\n{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.node()}, {os.cpu_count()} cores; worlds "
          f"{worlds}, validation split, variants {names}, prompt seed 0; {wall:.0f} s")
    print("\n| world | frozen hard / normal ADE (m) | " + " | ".join(f"{n} hard / normal / near" for n in names)
          + " | fine-tuned hard / normal / near | hard gap left by " + names[0] + " |")
    print("|---|---|" + "---|" * (len(names) + 2))
    records = []
    for w in worlds:
        fz = {k: weighted(outputs, w, "frozen", roadblocks[w], 0, s) for k, s in SUBSETS.items()}
        rec = {"world": w, "frozen": fz, "bound": {k: ratio(bound_ade, w, s) for k, s in SUBSETS.items()},
               "bound_seconds": tuned[w][1]}
        for n in names:
            rec[n] = {k: ratio(lambda w_, s_: weighted(outputs, w_, n, roadblocks[w_], 0, s_), w, s)
                      for k, s in SUBSETS.items()}
            rec[n + "_per_roadblock"] = {
                rb: weighted(outputs, w, n, [rb], 0, ("hard",)) / weighted(outputs, w, "frozen", [rb], 0, ("hard",))
                for rb in roadblocks[w]}
        rec["bound_per_roadblock"] = {
            rb: (lambda rows: sum(r.ade * r.n_frames for r in rows) / sum(r.n_frames for r in rows))(
                [r for r in tuned[w][0] if r.roadblock_id == rb and r.subset == "hard"])
            / weighted(outputs, w, "frozen", [rb], 0, ("hard",)) for rb in roadblocks[w]}
        left = (rec[names[0]]["hard"] - rec["bound"]["hard"]) / (1 - rec["bound"]["hard"])
        rec["gap_left"] = left
        records.append(rec)
        cells = [f"{rec[n]['hard']:.2f} / {rec[n]['normal']:.2f} / {rec[n]['near']:.2f}" for n in names]
        b = rec["bound"]
        print(f"| {w} | {fz['hard']:.3f} / {fz['normal']:.3f} | " + " | ".join(cells)
              + f" | {b['hard']:.2f} / {b['normal']:.2f} / {b['near']:.2f} | {left:.0%} |")
    print("\nper roadblock, hard vs frozen: " + names[0] + " | fine-tuned")
    for rec in records:
        print(f"  world {rec['world']}: " + ", ".join(
            f"{rb} {rec[names[0] + '_per_roadblock'][rb]:.2f} | {rec['bound_per_roadblock'][rb]:.2f}"
            for rb in rec["bound_per_roadblock"]))
    if args.out:
        with open(args.out, "a") as f:
            for rec in records:
                f.write(json.dumps(rec) + "\n")


if __name__ == "__main__":
    main()
