"""Table 3 of the paper on a synthetic world: frozen, `clap` and `clap_aug` (and the soft-prompt pair) on hard and
normal test frames, matched and shifted, the shift both as the classical editor makes it and as the world renders
its own rain and dusk (issue 17).

Steps, each cached or idempotent, so a rerun in the same folders redoes nothing:
1. the world's own rain and dusk for the test split (`clap world render-weather`);
2. the classical editor over the scenario roadblocks' trainval and test frames (`clap augment`);
3. the methods with every seed, evaluated in every view (`clap prompts train --eval-views ...`);
4. the evaluation report, whose Table 3 section this prints, and the figures as JSON.

Usage: python -m benchmarks.augment_table3 --world DIR --catalog DIR [--seeds 3] [--methods frozen,clap,clap_aug]
The catalog must hold the world ingested, a planner and its predictions (a `clap demo` workdir's catalog).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from datetime import datetime, timezone
from pathlib import Path

VIEWS = ("clear", "rain/edited", "dusk/edited", "rain/world", "dusk/world")


def main(argv: list[str] | None = None) -> None:
    from benchmarks.partition_pipeline import quiet_prefect_env

    quiet_prefect_env()
    parser = argparse.ArgumentParser()
    parser.add_argument("--world", type=Path, required=True)
    parser.add_argument("--catalog", type=Path, required=True)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--methods", default="frozen,clap,clap_aug,soft_prompt,soft_prompt_aug")
    parser.add_argument("--out", type=Path, default=None, help="report folder (default: CATALOG/../report_table3)")
    args = parser.parse_args(argv)

    from clap.augment.editors import EditorSpec
    from clap.augment.settings import AugmentSettings
    from clap.catalog import Catalog
    from clap.evaluate.report import write_evaluation_report
    from clap.evaluate.summary import condition_means, read_evaluation
    from clap.methods.settings import ClapSettings
    from clap.planner.artifacts import latest_planner
    from clap.sim.weather import render_weather
    from flows.augment import augment_flow
    from flows.train import clap_flow

    catalog, world = str(args.catalog.resolve()), args.world.resolve()
    cat = Catalog(catalog)
    planner = latest_planner(cat)
    oracle, geofence = str(world / "oracle" / "labels.parquet"), str(world / "maps" / "roadblocks.geojson")
    timings = {}
    t0 = time.perf_counter()
    weather = render_weather(world, ("rain", "dusk"), ("test",), show_progress=False)
    timings["world weather (test split)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    from tasks.train import build_partition

    build_partition.fn(catalog, oracle)
    aug = augment_flow(catalog, EditorSpec("classical"), AugmentSettings(), ("trainval", "test"), None, "oracle",
                       show_progress=False)
    timings["classical augmentation"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    methods = tuple(m for m in args.methods.split(",") if m)
    run = clap_flow(catalog, planner, oracle, geofence, methods, tuple(range(args.seeds)), ClapSettings(),
                    show_progress=False, eval_views=VIEWS)
    timings["prompt jobs"] = time.perf_counter() - t0
    out = args.out or args.catalog.resolve().parent / "report_table3"
    report = write_evaluation_report(cat, out, "test", planner.backbone_hash, "clap")
    cols = condition_means(read_evaluation(cat, "test", planner.backbone_hash, view=None))
    kept = aug.counts
    result = {
        "date": f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC", "machine": platform.node(),
        "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
        "planner": planner.backbone_hash, "seeds": args.seeds, "methods": methods, "jobs": len(run.job_states),
        "trained": run.trained, "timings_s": timings, "weather_written": weather.written,
        "augment": {"edited": kept.edited, "cached": kept.cached, "rejected": kept.rejected, "retried": kept.retried},
        "table3": {k: {m: {x: v[x] for x in ("hard", "normal", "hard_std", "normal_std", "n_seeds")}
                       for m, v in col.items()} for k, col in cols.items()},
    }
    (out / "table3.json").write_text(json.dumps(result, indent=1))
    text = report.markdown.read_text()
    start = text.find("## Table 3")
    print(text[start:text.find("\n## ", start + 5)] if start >= 0 else "no Table 3 in the report")
    print(json.dumps({k: v for k, v in result.items() if k != "table3"}, indent=1))
    print(f"wrote {out / 'table3.json'} and {report.markdown}")


if __name__ == "__main__":
    main()
