"""The CLAP table over several worlds, the way a user meets the method: `clap demo --seed S` on each world (its own
planner, its own fine-tuned bound), then one table of the mean over worlds with the spread beside it.

Issue 15's final table reads the report worlds (research/worlds.py: 101, 102, 103), each once, with 3 prompt seeds.
Per world the ratios are against that world's frozen planner, frame-weighted over the six scenario roadblocks' test
frames and averaged over prompt seeds; the summary gives their mean, min-max and worst world for the hard frames,
the normal frames and the normal frames just before and after an event, and the fine-tuned bound of each world's
planner (every weight trained on the pooled trainval frames, from its diagnostics).

Usage: python -m benchmarks.worlds_table --root DIR [--worlds 101,102,103] [--methods a,b] [--seeds 3]
       python -m benchmarks.worlds_table --quick   # two tiny worlds, smoke-test budgets: checks it runs
Each world's work folder is DIR/world-S (world/, catalog/, report/); a rerun reuses the cached jobs.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

SUBSETS = {"hard": ("hard",), "normal": ("normal",), "next to an event": ("normal_before", "normal_after")}
# the event-adjacent target holds for each side of the event on its own
SIDES = {"before": ("normal_before",), "after": ("normal_after",)}
DEFAULT_METHODS = "frozen,clap,soft_prompt_mixture,lora"
# issue 28's targets for the shipped method, per world unless "mean"
TARGETS = {"mean hard": 0.65, "worst hard": 0.75, "normal": 1.00, "before": 1.05, "after": 1.05}


def world_ratios(evaluation, methods: list[str]) -> dict[str, dict[str, float]]:
    """method -> subset label -> frame-weighted ADE over frozen's (mean over seeds), from one world's evaluation
    rows (per-roadblock scope only); ``collisions``: the share of scored hard and normal frames whose plan
    collides (mean over seeds, not a ratio), ``hard collisions`` the same over hard frames."""
    ev = evaluation[evaluation.scope == evaluation.roadblock_id]
    out: dict[str, dict[str, float]] = {}

    def mean_over_seeds(method: str, subsets: tuple[str, ...], value: str, weight: str) -> float:
        rows = ev[(ev.method == method) & ev.subset.isin(subsets) & ev[value].notna()]
        per_seed = [(g[value] * g[weight]).sum() / g[weight].sum() for _, g in rows.groupby("seed")
                    if g[weight].sum() > 0]
        return sum(per_seed) / len(per_seed) if per_seed else float("nan")

    for m in methods:
        out[m] = {label: mean_over_seeds(m, subsets, "ade", "n_frames")
                  / mean_over_seeds("frozen", subsets, "ade", "n_frames")
                  for label, subsets in {**SUBSETS, **SIDES}.items()}
        out[m]["collisions"] = mean_over_seeds(m, ("hard", "normal"), "collision_rate", "n_scored")
        out[m]["hard collisions"] = mean_over_seeds(m, ("hard",), "collision_rate", "n_scored")
    return out


def target_lines(name: str, per_world: dict[int, dict[str, dict[str, float]]]) -> list[str]:
    """One line per target of TARGETS (and collisions against frozen): met or not, with the figures."""
    worlds = list(per_world)
    hard = {w: per_world[w][name]["hard"] for w in worlds}
    lines = []
    mean_hard = sum(hard.values()) / len(hard)
    lines.append(f"mean hard {mean_hard:.3f}x (target <= {TARGETS['mean hard']}x): "
                 f"{'met' if mean_hard <= TARGETS['mean hard'] else 'NOT met'}")
    worst = max(hard, key=hard.get)
    lines.append(f"worst world hard {hard[worst]:.3f}x (world {worst}; target <= {TARGETS['worst hard']}x): "
                 f"{'met' if hard[worst] <= TARGETS['worst hard'] else 'NOT met'}")
    for label in ("normal", "before", "after"):
        over = {w: per_world[w][name][label] for w in worlds if per_world[w][name][label] > TARGETS[label]}
        lines.append(f"{label} <= {TARGETS[label]:.2f}x on every world: "
                     + ("met" if not over else "NOT met (" + ", ".join(f"world {w} {v:.2f}x" for w, v in over.items())
                                               + ")"))
    more = {w: (per_world[w][name]["collisions"], per_world[w]["frozen"]["collisions"]) for w in worlds
            if per_world[w][name]["collisions"] > per_world[w]["frozen"]["collisions"]}
    lines.append("no more collisions than frozen on any world: "
                 + ("met" if not more else "NOT met (" + ", ".join(f"world {w} {a:.1%} vs {b:.1%}"
                                                                   for w, (a, b) in more.items()) + ")"))
    return lines


def main(argv: list[str] | None = None) -> None:
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")  # as `clap` does
    from clap.methods.registry import PRODUCT_METHOD
    from research.multiworld import spread_cell
    from research.worlds import REPORT_WORLDS

    parser = argparse.ArgumentParser()
    parser.add_argument("--root", type=Path)
    parser.add_argument("--worlds", default=",".join(map(str, REPORT_WORLDS)))
    parser.add_argument("--methods", default=DEFAULT_METHODS)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="two tiny worlds, 1 seed, smoke-test budgets")
    parser.add_argument("--target-method", default=PRODUCT_METHOD, help="the method whose targets are checked")
    parser.add_argument("--json", type=Path, default=None, help="write every world's figures here")
    args = parser.parse_args(argv)
    if args.root is None and not args.quick:
        parser.error("--root is required (or --quick)")

    import numpy as np

    from clap.catalog import Catalog
    from clap.evaluate.summary import read_evaluation
    from clap.methods.registry import parse_methods
    from clap.refresh.template import TemplateOptions
    from clap.sim.presets import preset
    from flows.demo import demo_flow

    methods = list(parse_methods(args.methods))
    if "frozen" not in methods:
        methods.insert(0, "frozen")
    worlds = [int(w) for w in args.worlds.split(",")]
    preset_name = "demo"
    if args.quick:
        args.root = Path(tempfile.mkdtemp(prefix="clap-bench-worlds-"))
        worlds, args.seeds, preset_name = [1, 2], 1, "tiny"
    per_world, bound, bound_normal, wall = {}, {}, {}, {}
    for w in worlds:
        t0 = time.perf_counter()
        # clear frames only: the table compares worlds; rain and dusk are Table 3's question (augment_table3)
        options = TemplateOptions(methods=tuple(methods), seeds=args.seeds, quick=args.quick, conditions=())
        run = demo_flow(str((args.root / f"world-{w}").resolve()), preset(preset_name), w, options,
                        show_progress=False)
        wall[w] = time.perf_counter() - t0
        evaluation = read_evaluation(Catalog(run.catalog), "test", run.planner.backbone_hash)
        per_world[w] = world_ratios(evaluation, methods)
        d = run.diagnostics
        bound[w] = (d["finetune_hard_ade"] / d["hard_ade"]) if d.get("finetune_hard_ade") is not None else np.nan
        bound_normal[w] = ((d["finetune_normal_ade"] / d["normal_ade"]) if d.get("finetune_normal_ade") is not None
                           else np.nan)
        print(f"world {w}: planner {run.planner.backbone_hash}, frozen hard {d['hard_ade']:.3f} m / normal "
              f"{d['normal_ade']:.3f} m, {wall[w]:.0f} s", flush=True)

    print(f"\n{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.node()}, {os.cpu_count()} cores; preset "
          f"{preset_name}, worlds {worlds}, {args.seeds} prompt seeds, test frames; {sum(wall.values()):.0f} s")
    print("\n| method | " + " | ".join(f"{label}: mean (min-max, worst world)" for label in SUBSETS) + " | "
          + " | ".join(f"world {w} hard / normal" for w in worlds) + " |")
    print("|---|" + "---|" * (len(SUBSETS) + len(worlds)))
    for m in methods[1:]:
        cells = []
        for label in SUBSETS:
            cells.append(spread_cell({w: per_world[w][m][label] for w in worlds}))
        cells += [f"{per_world[w][m]['hard']:.2f} / {per_world[w][m]['normal']:.2f}" for w in worlds]
        print(f"| {m} | " + " | ".join(cells) + " |")
    print(f"| every weight fine-tuned (pooled trainval) | {np.nanmean(list(bound.values())):.3f}x "
          f"({min(bound.values()):.2f}-{max(bound.values()):.2f}) | {np.nanmean(list(bound_normal.values())):.3f}x | "
          "| " + " | ".join(f"{bound[w]:.2f} / {bound_normal[w]:.2f}" for w in worlds) + " |")

    print("\nper world: ADE vs frozen on hard / normal / normal just before / just after an event; collisions: share "
          "of scored hard and normal frames whose plan collides (hard frames alone in brackets)\n")
    print("| world | method | hard | normal | before | after | collisions |")
    print("|---|---|---|---|---|---|---|")
    for w in worlds:
        for m in methods:
            r = per_world[w][m]
            print(f"| {w} | {m} | {r['hard']:.3f} | {r['normal']:.3f} | {r['before']:.3f} | {r['after']:.3f} | "
                  f"{r['collisions']:.1%} ({r['hard collisions']:.1%}) |")
        print(f"| {w} | fine-tuned bound | {bound[w]:.3f} | {bound_normal[w]:.3f} | | | |")
    if args.target_method in methods:
        print(f"\ntargets for {args.target_method}:")
        for line in target_lines(args.target_method, per_world):
            print("- " + line)
    if args.json:
        import json

        args.json.write_text(json.dumps({"worlds": {str(w): per_world[w] for w in worlds},
                                         "bound": {str(w): [bound[w], bound_normal[w]] for w in worlds},
                                         "seconds": {str(w): wall[w] for w in worlds}}, indent=1))


if __name__ == "__main__":
    main()
