"""The logged futures of a world scored as plans against their own scenes and map (docs/evaluation.md).

    python -m benchmarks.ground_truth_safety WORLD [WORLD ...] [--splits trainval,test]

Each world (``clap world generate``) is ingested into a scratch catalog beside it (WORLD-safety-catalog, replaced),
then every sample's logged future is scored with clap.evaluate.frame_safety. The human driver should collide with
nothing and stay on the road; comfort is where a logged driver can fall short, and the run says which bound.
"""

from __future__ import annotations

import argparse
import shutil
from collections import Counter
from pathlib import Path

import numpy as np

from clap.catalog import Catalog
from clap.evaluate.safety import comfort_exceeded
from clap.evaluate.frame_safety import SUB_SCORES, SafetyInputs
from clap.navsim.staging import commit_ingest, ingest_config_hash, stage_log
from clap.navsim.discover import discover_logs
from clap.navsim.roadblocks import make_strategy
from clap.navsim.settings import IngestSettings
from clap.sim.world import drivable_area


def ingest(world: Path, splits: list[str], root: Path) -> Catalog:
    if root.exists():
        shutil.rmtree(root)
    cat = Catalog(root)
    for split in splits:
        settings = IngestSettings(split=split, strategy="geofence", geofence=str(world / "maps" / "roadblocks.geojson"))
        strategy = make_strategy(settings.strategy, settings.geofence)
        staged = [stage_log(cat, ref, settings, strategy) for ref in discover_logs(world, split)]
        commit_ingest(cat, staged, settings, ingest_config_hash(settings, strategy), "benchmark", str(world))
    return cat


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("worlds", nargs="+", type=Path)
    parser.add_argument("--splits", default="trainval,test")
    args = parser.parse_args(argv)
    print("| world | samples | scored | collisions | " + " | ".join(SUB_SCORES) + " | comfort fails by bound |")
    print("|---|---|---|---|" + "---|" * len(SUB_SCORES) + "---|")
    for world in args.worlds:
        world = world.resolve()
        cat = ingest(world, args.splits.split(","), world.parent / f"{world.name}-safety-catalog")
        samples = cat.read_table("samples").to_pandas()
        tokens = samples.token.tolist()
        futures = np.stack([np.array([list(p) for p in f]) for f in samples.future])
        scored = SafetyInputs.load(cat, tokens, drivable_area(world)).score(tokens, futures)
        means = [f"{np.nanmean(scored.values[k]):.3f}" for k in SUB_SCORES]
        bounds = Counter(b for i in np.flatnonzero(scored.values["comfort"] < 1) for b in comfort_exceeded(futures[i]))
        print(f"| {world.name} | {len(tokens)} | {int(scored.scored.sum())} | {int(scored.collided.sum())} | "
              + " | ".join(means) + f" | {', '.join(f'{k} {n}' for k, n in bounds.most_common()) or '-'} |")


if __name__ == "__main__":
    main()
