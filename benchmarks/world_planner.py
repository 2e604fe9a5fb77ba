"""World generation and planner pretraining time on this machine (goal: <= 5 min together on 2 cores).

Runs the stages of `clap demo` one after another in this process, timing each:
world generation (2 worker processes), ingestion of the three splits (library
path), decoding the pretrain images, pretraining, and the report's extra work.

Usage: python -m benchmarks.world_planner [--preset demo] [--seed 0] [--out DIR] [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--preset", default="demo")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--quick", action="store_true", help="the tiny preset, 1 pretraining epoch")
    args = parser.parse_args(argv)
    if args.quick:
        args.preset = "tiny"

    import torch

    from clap.catalog import Catalog
    from clap.planner.data import load_split, scene_words
    from clap.planner.pretrain import PlannerSettings
    from clap.planner.reference import ReferencePlanner
    from clap.planner.train import train
    from clap.sim.catalog import ingest_world
    from clap.sim.presets import preset
    from clap.sim.world import generate_world

    out = args.out or Path(tempfile.mkdtemp(prefix="clap-bench-world-"))
    times = {}
    t0 = time.perf_counter()
    summary = generate_world(preset(args.preset), args.seed, out / "world", show_progress=False)
    times["world generation"] = time.perf_counter() - t0

    geofence = out / "world" / "maps" / "roadblocks.geojson"
    catalog = Catalog(out / "catalog")
    t0 = time.perf_counter()
    ingest_world(out / "world", catalog, "bench")
    times["ingestion (3 splits)"] = time.perf_counter() - t0

    ps = PlannerSettings()
    if args.quick:
        ps = dataclasses.replace(ps, pretrain=dataclasses.replace(ps.pretrain, epochs=1))
    t0 = time.perf_counter()
    data = load_split(catalog, "pretrain", ps.config.cameras, show_progress=False)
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
