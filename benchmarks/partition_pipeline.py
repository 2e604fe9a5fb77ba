"""The partition pipeline on a synthetic world, measured against the world's oracle (issue 16).

1. Cost: the dry run's dollars per 1,000 routes for Claude at 800x450 through the Message Batches API with the
   prefix cached, against 1920x1080 sent one by one without a cache; the share of routes triage skips.
2. Partition quality: precision and recall of the challenging frames against the oracle, overall and per step, for
   the kinematic labeler and for the Claude labeler driven by a fake Messages API (on loopback, through the real
   SDK) that answers from the oracle's phases with noise (tests.fakes.messages_api.OracleAnswerer's defaults).
3. Training: `clap` and `clap_paper` trained on each partition, every one evaluated on the oracle's test labels,
   against the same methods trained on the oracle's partition.

Usage: python -m benchmarks.partition_pipeline --workdir DIR [--seed 0] [--seeds 3] [--methods clap,clap_paper]
       python -m benchmarks.partition_pipeline --quick   # the tiny world, smoke-test budgets: checks it runs
A rerun in the same DIR reuses every cached stage and job.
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

SPLITS = ("trainval", "test")


def hard_normal(evaluation, method: str) -> tuple[float, float]:
    """Frame-weighted hard and normal ADE of one method's per-roadblock rows, mean over seeds."""
    ev = evaluation[(evaluation.method == method) & (evaluation.scope == evaluation.roadblock_id)]
    out = []
    for subset in ("hard", "normal"):
        rows = ev[ev.subset == subset]
        seeds = [(g.ade * g.n_frames).sum() / g.n_frames.sum() for _, g in rows.groupby("seed")]
        out.append(sum(seeds) / len(seeds) if seeds else float("nan"))
    return out[0], out[1]


def quiet_prefect_env() -> None:
    """Prefect settings of a long unattended run, as `clap` sets them; before Prefect is imported."""
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")


def main(argv: list[str] | None = None) -> None:
    quiet_prefect_env()
    parser = argparse.ArgumentParser()
    parser.add_argument("--workdir", type=Path)
    parser.add_argument("--seed", type=int, default=0, help="world seed")
    parser.add_argument("--seeds", type=int, default=3, help="prompt seeds")
    parser.add_argument("--methods", default="clap,clap_paper")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    if args.workdir is None and not args.quick:
        parser.error("--workdir is required (or --quick)")

    import pandas as pd

    from clap.catalog import Catalog
    from clap.evaluate.summary import read_evaluation
    from clap.labeling.labelers import LabelerSpec
    from tests.fakes.messages_api import FakeMessagesAPI, OracleAnswerer
    from tests.fakes.messages_server import serve
    from clap.labeling.routes import read_route_inputs
    from clap.labeling.settings import LabelSettings
    from clap.methods.settings import ClapSettings
    from clap.navsim.map_context import read_map_context
    from clap.partition.quality import partition_report
    from clap.refresh.budgets import QUICK_PROMPTS
    from clap.refresh.template import TemplateOptions
    from clap.sim.presets import preset
    from flows.train import clap_flow
    from flows.demo import demo_flow
    from flows.label import label_flow
    from flows.partition import partition_flow
    from tasks.labeling import plan_labeling

    methods = tuple(m for m in args.methods.split(",") if m != "frozen")
    preset_name = "demo"
    if args.quick:
        args.workdir = Path(tempfile.mkdtemp(prefix="clap-bench-partition-"))
        args.seeds, preset_name = 1, "tiny"
    options = TemplateOptions(methods=("frozen", *methods), seeds=args.seeds, quick=args.quick, conditions=())
    clap_settings = QUICK_PROMPTS if args.quick else ClapSettings()
    seeds = tuple(range(args.seeds))
    t0 = time.perf_counter()
    # the world, its planner, the kinematic labels and partition, and the methods trained on the oracle's partition
    # (clear frames only: augmentation answers another question, Table 3's)
    run = demo_flow(str(args.workdir.resolve()), preset(preset_name), args.seed, options, show_progress=False)
    catalog, planner = run.catalog, run.planner
    geofence = str(Path(run.world) / "maps" / "roadblocks.geojson")
    oracle = str(Path(run.world) / "oracle" / "labels.parquet")
    cat = Catalog(catalog)
    timings = {"demo (world, planner, kinematic labels, oracle-trained prompts)": time.perf_counter() - t0}

    # 1. cost of Claude, from the dry run
    cost = {}
    for name, settings in (("800x450 batch, cached", LabelSettings(mode="batch")),
                           ("1920x1080 sync, uncached", LabelSettings(image_width=1920, image_height=1080))):
        plan = plan_labeling.fn(catalog, LabelerSpec("claude", settings), SPLITS, planner.backbone_hash, geofence)
        every = len(plan.plan.send) + len(plan.plan.triaged) + len(plan.plan.cached)
        # per 1,000 routes sent: the dry run's dollars of the routes it would send, scaled
        dollars = plan.to_send.dollars if "batch" in name else plan.to_send.dollars_sync_uncached
        cost[name] = {"routes": every, "to_send": len(plan.plan.send), "triaged": len(plan.plan.triaged),
                      "per_1000_routes": 1000 * dollars / max(1, len(plan.plan.send)),
                      "prefix_cached": plan.to_send.prefix_cached}
    routes = read_route_inputs(cat, SPLITS, read_map_context(geofence))
    frames_per_route = sum(len(r.frames) for r in routes) / len(routes)

    # 2. the Claude labeler through the SDK against a fake that answers from the oracle with noise
    t1 = time.perf_counter()
    api = FakeMessagesAPI(OracleAnswerer.from_oracle(pd.read_parquet(oracle), routes, seed=args.seed))
    saved = {k: os.environ.get(k) for k in ("ANTHROPIC_BASE_URL", "ANTHROPIC_API_KEY")}
    with serve(api) as url:
        os.environ["ANTHROPIC_BASE_URL"], os.environ["ANTHROPIC_API_KEY"] = url, "fake-key"
        try:
            label_flow(catalog, LabelerSpec("claude", LabelSettings(requests_per_minute=6000)),
                       planner.backbone_hash, SPLITS, geofence, show_progress=False)
        finally:  # the fake's address must not outlive it (a caller's own key, if any, comes back)
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    partition_flow(catalog, "claude", planner.backbone_hash)
    timings["claude-fake labels and partition"] = time.perf_counter() - t1
    quality = {source: partition_report(cat, source).as_json() for source in ("kinematic", "claude")}

    # 3. the same methods trained on each labeler partition, evaluated on the oracle's test labels
    results = {"oracle": read_evaluation(cat, "test", planner.backbone_hash, "oracle")}
    for source in ("kinematic", "claude"):
        t2 = time.perf_counter()
        version = cat.latest_commit_for("partition", {"source": source}).version
        clap_flow(catalog, planner, oracle, geofence, ("frozen", *methods), seeds, clap_settings, labels=source,
                  eval_labels="oracle", label_partition_version=version, show_progress=False)
        results[source] = read_evaluation(cat, "test", planner.backbone_hash, source, "oracle")
        timings[f"prompts trained on {source}"] = time.perf_counter() - t2

    frozen_hard, frozen_normal = hard_normal(results["oracle"], "frozen")
    table = {}
    for source, ev in results.items():
        for m in methods:
            hard, normal = hard_normal(ev, m)
            table[(m, source)] = {"hard": hard, "normal": normal, "hard_vs_frozen": hard / frozen_hard,
                                  "normal_vs_frozen": normal / frozen_normal}

    print(f"\n{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.node()}, {os.cpu_count()} cores, "
          f"{platform.processor() or platform.machine()}; world {preset_name} seed {args.seed}, planner "
          f"{planner.backbone_hash}, {len(seeds)} prompt seeds; {sum(timings.values()):.0f} s")
    for stage, seconds in timings.items():
        print(f"- {stage}: {seconds:.0f} s")
    print(f"\nCost (dry run; {len(routes)} routes of trainval and test, {frames_per_route:.1f} frames each):")
    for name, c in cost.items():
        print(f"- {name}: ${c['per_1000_routes']:.2f} per 1,000 routes sent; triage skips {c['triaged']} of "
              f"{c['routes']} routes ({c['triaged'] / c['routes']:.0%}); prefix cached: {c['prefix_cached']}")
    print("\nPartition against the oracle (trainval + test frames of the scenario roadblocks):")
    print("| labeler | proposed: precision / recall | after validation | after coherence (the partition) | "
          "challenging frames outside the scenario roadblocks |")
    print("|---|---|---|---|---|")
    for source, q in quality.items():
        cells = [f"{s['precision']:.0%} / {s['recall']:.0%} ({s['challenging']})" for s in q["stages"].values()]
        print(f"| {source} | " + " | ".join(cells) + f" | {q['challenging_outside_reference']} |")
    print("\nPrompts trained on each partition, evaluated on the oracle's test labels (ADE@4s, mean over seeds):")
    print("| method | trained on | hard (m) | vs frozen | vs trained on oracle | normal (m) | vs frozen |")
    print("|---|---|---|---|---|---|---|")
    for (m, source), v in table.items():
        ref = table[(m, "oracle")]["hard"]
        print(f"| {m} | {source} | {v['hard']:.3f} | {v['hard_vs_frozen']:.3f}x | {v['hard'] / ref:.3f}x | "
              f"{v['normal']:.3f} | {v['normal_vs_frozen']:.3f}x |")
    print(f"| frozen | - | {frozen_hard:.3f} | 1 | | {frozen_normal:.3f} | 1 |")
    out = args.workdir / "partition_pipeline.json"
    out.write_text(json.dumps({"cost": cost, "quality": quality, "frames_per_route": frames_per_route,
                               "table": {f"{m}/{s}": v for (m, s), v in table.items()}, "timings": timings},
                              indent=1))
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
