"""The CLAP table on a `clap demo` work folder: every method, several seeds, through the product's own flow.

Runs the cached CLAP flow (jobs already trained by `clap demo` with the same
settings come from the cache), writes the report, and prints Table 1 with the
seconds each method's training took per roadblock (from the prompts table).

Usage: python -m benchmarks.clap_table --workdir demo_data [--seeds 3] [--methods a,b] [--protocol test]
       python -m benchmarks.clap_table --quick   # a tiny world made here, smoke-test budgets: checks it runs
Run it with the same PREFECT_HOME as the demo (`make demo` uses ./.prefect) to reuse the demo's jobs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path


def print_normal_views(evaluation, methods: list[str]) -> None:
    """The normal frames without the roadblock holding the largest share of the frozen planner's normal-frame error
    (it can carry the normal column alone, research/journal.md round 21), and those before and after the event."""
    frozen_normal = evaluation[(evaluation.method == "frozen") & (evaluation.subset == "normal")]
    if frozen_normal.empty:
        return
    heavy = (frozen_normal.ade * frozen_normal.n_frames).groupby(frozen_normal.roadblock_id).sum().idxmax()

    def seed_mean(rows):
        per_seed = [(g.ade * g.n_frames).sum() / g.n_frames.sum() for _, g in rows.groupby("seed")]
        return sum(per_seed) / len(per_seed), int(rows[rows.seed == rows.seed.min()].n_frames.sum())

    print(f"\nnormal frames without {heavy}, and before / after the event (vs frozen, mean over seeds):")
    print("| method | without | before the event | after the event |\n|---|---|---|---|")
    for m in methods:
        cells = []
        for subset, skip in (("normal", heavy), ("normal_before", None), ("normal_after", None)):
            rows = evaluation[(evaluation.method == m) & (evaluation.subset == subset)
                              & (evaluation.roadblock_id != skip)]
            base = evaluation[(evaluation.method == "frozen") & (evaluation.subset == subset)
                              & (evaluation.roadblock_id != skip)]
            if rows.empty or base.empty:
                cells.append("-")
                continue
            (v, n), (f, _) = seed_mean(rows), seed_mean(base)
            cells.append(f"{v:.3f} m ({v / f:.2f}x, {n} frames)")
        print(f"| {m} | " + " | ".join(cells) + " |")


def quick_workdir() -> Path:
    """A tiny world, ingested, with a reference planner pretrained for one epoch: what --quick runs on."""
    from clap.catalog import Catalog
    from clap.planner.pretrain import PlannerSettings, pretrain_planner
    from clap.planner.train import TrainSettings
    from clap.sim.catalog import ingest_world
    from clap.sim.presets import preset
    from clap.sim.world import generate_world

    workdir = Path(tempfile.mkdtemp(prefix="clap-bench-table-"))
    generate_world(preset("tiny"), 0, workdir / "world", show_progress=False)
    catalog = ingest_world(workdir / "world", Catalog(workdir / "catalog"), "bench")
    pretrain_planner(catalog, workdir / "world" / "maps" / "roadblocks.geojson",
                     PlannerSettings(pretrain=TrainSettings(epochs=1)), "bench", show_progress=False)
    return workdir


def main(argv: list[str] | None = None) -> None:
    # as the CLI does: no telemetry heartbeat from the temporary server (it fails on a busy sqlite file)
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    from clap.methods.registry import ALL_METHODS

    parser = argparse.ArgumentParser()
    parser.add_argument("--workdir", type=Path, help="a `clap demo` work folder (world/ and catalog/)")
    parser.add_argument("--methods", default=",".join(ALL_METHODS))
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--protocol", default="test", choices=("test", "validation"))
    parser.add_argument("--quick", action="store_true", help="a tiny world made here, 1 seed, 4 + 4 rows, 2 + 2 "
                                                             "epochs: checks the benchmark runs")
    args = parser.parse_args(argv)
    if args.workdir is None and not args.quick:
        parser.error("--workdir is required (or --quick)")

    from clap.catalog import Catalog
    from clap.evaluate.report import write_evaluation_report
    from clap.evaluate.summary import relative
    from clap.methods.settings import ClapSettings
    from clap.planner.artifacts import latest_planner
    # as `clap` does: a new PREFECT_HOME's first start outlasts Prefect's 20 s default on a 2-core VM (clap_cli/console.py)
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")
    from flows.train import clap_flow

    settings = ClapSettings()
    if args.quick:
        args.workdir, args.seeds = quick_workdir(), 1
        settings = ClapSettings(m=4, n=4, stage1_epochs=2, stage2_epochs=2)
    world, catalog_root = args.workdir / "world", str(args.workdir / "catalog")
    catalog = Catalog(catalog_root)
    planner = latest_planner(catalog)
    methods = tuple(m for m in args.methods.split(",") if m)
    t0 = time.perf_counter()
    run = clap_flow(catalog_root, planner, str(world / "oracle" / "labels.parquet"),
                    str(world / "maps" / "roadblocks.geojson"), methods, tuple(range(args.seeds)), settings,
                    args.protocol, show_progress=False)
    wall = time.perf_counter() - t0
    split = "test" if args.protocol == "test" else "val"
    report = write_evaluation_report(catalog, args.workdir / f"report_{split}", split, planner.backbone_hash)
    prompts = catalog.read_table("prompts").to_pandas()
    prompts = prompts[(prompts.protocol == args.protocol) & (prompts.backbone_hash == planner.backbone_hash)]
    seconds = prompts.groupby("method").train_seconds.mean().to_dict()

    print(f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.node()}, {os.cpu_count()} cores; planner "
          f"{planner.backbone_hash}; {args.seeds} seeds; {len(run.job_states)} jobs ({run.trained} trained) in "
          f"{wall:.0f} s; split {split}")
    ref = report.means.get("frozen")
    print("\n| method | hard ADE@4s | normal ADE@4s | overall | hard vs frozen | normal vs frozen | seeds "
          "| train s per job |")
    print("|---|---|---|---|---|---|---|---|")
    for m, v in report.means.items():
        spread = lambda k: f" ± {v[k + '_std']:.3f}" if v["n_seeds"] > 1 else ""  # noqa: E731
        secs = f"{seconds[m]:.1f}" if m in seconds else "-"
        print(f"| {m} | {v['hard']:.3f}{spread('hard')} | {v['normal']:.3f}{spread('normal')} | {v['overall']:.3f} | "
              f"{relative(v['hard'], ref['hard']) if ref else '-'} | {relative(v['normal'], ref['normal']) if ref else '-'}"
              f" | {v['n_seeds']} | {secs} |")
    from clap.evaluate.summary import coverage_warnings, gate_rates, read_evaluation

    evaluation = read_evaluation(catalog, split, planner.backbone_hash)
    for line in coverage_warnings(evaluation):
        print(f"not comparable: {line}")
    print_normal_views(evaluation, list(report.means))
    rates = gate_rates(evaluation)
    if rates:
        print(f"\nper-frame rule on the {split} labels (share of frames given the prompts, mean over seeds):")
        print("| method | hard frames on | normal frames on | balanced accuracy |\n|---|---|---|---|")
        for m, r in rates.items():
            print(f"| {m} | {r['hard_on']:.1%} | {r['normal_on']:.1%} | {r['balanced_accuracy']:.3f} |")
    print(f"\nreport: {report.markdown}")
    print(json.dumps({"methods": {m: {k: round(v[k], 4) for k in ("hard", "normal", "overall")}
                                  for m, v in report.means.items()}}))


if __name__ == "__main__":
    main()
