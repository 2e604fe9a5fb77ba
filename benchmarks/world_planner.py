"""World generation and planner pretraining time on this machine (goal: <= 5 min together on 2 cores).

Runs the stages of `clap demo` one after another in this process, timing each:
world generation (2 worker processes), ingestion of the three splits (library
path), decoding the pretrain images, pretraining, and the report's extra work.

Usage: python benchmarks/world_planner.py [--preset demo] [--seed 0] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--preset", default="demo")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()

    import torch

    from clap.catalog import Catalog
    from clap.navsim.commit import commit_ingest, ingest_config_hash, stage_log
    from clap.navsim.discover import discover_logs
    from clap.navsim.roadblocks import make_strategy
    from clap.navsim.settings import IngestSettings
    from clap.planner.data import load_split, scene_words
    from clap.planner.pipeline import PlannerSettings
    from clap.planner.reference import ReferencePlanner
    from clap.planner.train import train
    from clap.sim.presets import preset
    from clap.sim.world import SPLITS, generate_world

    out = args.out or Path(tempfile.mkdtemp(prefix="clap-bench-world-"))
    times = {}
    t0 = time.perf_counter()
    summary = generate_world(preset(args.preset), args.seed, out / "world", show_progress=False)
    times["world generation"] = time.perf_counter() - t0

    geofence = out / "world" / "maps" / "roadblocks.geojson"
    catalog = Catalog(out / "catalog")
    t0 = time.perf_counter()
    for split in SPLITS:
        settings = IngestSettings(split=split, strategy="geofence", geofence=str(geofence))
        strategy = make_strategy("geofence", settings.geofence)
        staged = [stage_log(catalog, ref, settings, strategy) for ref in discover_logs(out / "world", split)]
        commit_ingest(catalog, staged, settings, ingest_config_hash(settings, strategy), "bench", str(out / "world"))
    times["ingestion (3 splits)"] = time.perf_counter() - t0

    ps = PlannerSettings()
    t0 = time.perf_counter()
    data = load_split(catalog, "pretrain", ps.config, show_progress=False)
    times["decode pretrain images"] = time.perf_counter() - t0
    torch.manual_seed(0)
    model = ReferencePlanner(ps.config)
    t0 = time.perf_counter()
    losses = train(model, data, ps.pretrain, scene_words(geofence), show_progress=False)
    times[f"pretraining ({ps.pretrain.epochs} epochs, {len(data):,} samples)"] = time.perf_counter() - t0

    print(f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.node()}, {os.cpu_count()} cores, "
          f"torch {torch.__version__} ({torch.get_num_threads()} threads); preset {args.preset}, seed {args.seed}; "
          f"frames {json.dumps(summary.frames)}")
    print("| stage | seconds |")
    print("|---|---|")
    for name, sec in times.items():
        print(f"| {name} | {sec:.1f} |")
    world_and_pretrain = times["world generation"] + sum(v for k, v in times.items() if k.startswith("pretraining"))
    print(f"| world generation + pretraining | {world_and_pretrain:.1f} |")
    print(f"| whole chain above | {sum(times.values()):.1f} |")
    print(f"final pretraining loss {losses[-1]:.3f}")


if __name__ == "__main__":
    main()
