"""The worlds of the multi-world protocol (research/journal.md, "The multi-world protocol"), built once and cached.

A world is a demo-preset synthetic world at one seed, ingested into its own catalog, with its own reference planner
pretrained on its pretrain split: exactly what ``clap demo --seed S`` builds before any prompt, without Prefect. Each
lives in ROOT/world-S; a finished build leaves ROOT/world-S/ready.json, so a later round reads the cached world and
planner and costs prompt training only. A half-built folder (no ready.json) is built again from scratch.

Usage: python -m research.worlds --root DIR [--seeds 1,2,3,4]      (default: the development worlds)
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

# Chosen before the first round and never changed: every choice is made on the mean over the development worlds'
# validation splits; the report worlds are read once, for the final table. Seed 0 is neither (its test split has
# been read in 23 rounds). Issue 15 used development worlds 1-4 and report worlds 101-103; issue 28 (after the
# worlds changed, 2026-12-24) screens 301-310 and reports on 201-206, which no round reads. Every other seed stays
# out of research.
ISSUE15_DEV_WORLDS = (1, 2, 3, 4)
SCREEN_WORLDS = tuple(range(301, 311))
DEV_WORLDS = (303, 304, 305, 309, 310)  # issue 28: the screen's worst on hard and normal frames, and its median
REPORT_WORLDS = (201, 202, 203, 204, 205, 206)


def world_dir(root: Path, seed: int) -> Path:
    return Path(root) / f"world-{seed}"


def build_world(root: Path, seed: int, preset_name: str = "demo") -> dict:
    """Build (or read the cached) world ``seed`` under ``root``; returns its ready.json record."""
    from clap.catalog import Catalog
    from clap.planner.pretrain import PlannerSettings, pretrain_planner
    from clap.sim.catalog import ingest_world
    from clap.sim.presets import preset
    from clap.sim.world import generate_world

    out = world_dir(root, seed)
    ready = out / "ready.json"
    if ready.exists():
        return json.loads(ready.read_text())
    if out.exists():
        shutil.rmtree(out)  # half-built: nothing in it can be trusted
    t0 = time.perf_counter()
    generate_world(preset(preset_name), seed, out / "world", show_progress=False)
    t_world = time.perf_counter() - t0
    catalog = Catalog(out / "catalog")
    ingest_world(out / "world", catalog, "research")
    t0 = time.perf_counter()
    ref = pretrain_planner(catalog, out / "world" / "maps" / "roadblocks.geojson", PlannerSettings(), "research",
                           show_progress=False)
    record = {"seed": seed, "preset": preset_name, "planner": ref.backbone_hash,
              "world_seconds": round(t_world, 1), "pretrain_seconds": round(time.perf_counter() - t0, 1)}
    tmp = ready.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=1))
    tmp.replace(ready)
    return record


def planner_of(root: Path, seed: int):
    """The PlannerRef of built world ``seed``."""
    from clap.catalog import Catalog
    from clap.planner.artifacts import latest_planner

    record = json.loads((world_dir(root, seed) / "ready.json").read_text())
    return latest_planner(Catalog(str(world_dir(root, seed) / "catalog")), record["planner"])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--seeds", default=",".join(map(str, DEV_WORLDS)))
    args = parser.parse_args()
    for seed in (int(s) for s in args.seeds.split(",")):
        record = build_world(args.root, seed)
        print(json.dumps(record), flush=True)


if __name__ == "__main__":
    main()
