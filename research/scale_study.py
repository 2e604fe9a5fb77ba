"""Scale study: do CLAP and the soft prompt compare differently as the reference planner grows?

Pretrains reference planners of several sizes the same way (the demo's pretraining settings, the same `pretrain`
frames, the same seed; only the width, depth and heads differ) into a scratch copy of a demo catalog, then scores
the named variants on the validation split of each (research/validation_methods.py; test frames are never read).
The demo planner is not changed: the scratch catalog is a copy.

Usage: python -m research.scale_study --workdir demo_data --scratch /tmp/scale \
           --sizes 64x3x4,128x4x4 --variants clap,soft_prompt [--seeds 0] [--pretrain-only]
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path


def _size(text: str) -> tuple[int, int, int]:
    d, layers, heads = (int(x) for x in text.split("x"))
    return d, layers, heads


def prepare_scratch(workdir: Path, scratch: Path) -> None:
    """A private catalog beside a link to the demo's world, so new planners never become the demo's newest."""
    scratch.mkdir(parents=True, exist_ok=True)
    if not (scratch / "catalog").exists():
        shutil.copytree(workdir / "catalog", scratch / "catalog")
    if not (scratch / "world").exists():
        (scratch / "world").symlink_to((workdir / "world").resolve())


def planner_of_size(catalog_root: Path, world: Path, size: tuple[int, int, int]):
    """The scratch catalog's planner of this size, pretrained now (demo settings) if it has none yet."""
    from clap.catalog import Catalog
    from clap.planner.artifacts import latest_planner
    from clap.planner.pretrain import PlannerSettings, pretrain_planner
    from clap.planner.reference import PlannerConfig
    from clap.version import code_version

    d, layers, heads = size
    catalog = Catalog(str(catalog_root))
    for row in catalog.read_table("planners").to_pylist():
        cfg = json.loads(row["config_json"])
        if (cfg["d_model"], cfg["n_layers"], cfg["n_heads"]) == size:
            return latest_planner(catalog, row["backbone_hash"]), row["n_parameters"], row["train_seconds"]
    settings = PlannerSettings(config=PlannerConfig(d_model=d, n_layers=layers, n_heads=heads))
    t0 = time.perf_counter()
    ref = pretrain_planner(catalog, world / "maps" / "roadblocks.geojson", settings, code_version("clap.planner.pretrain"))
    row = next(r for r in catalog.read_table("planners").to_pylist() if r["backbone_hash"] == ref.backbone_hash)
    print(f"pretrained {d}x{layers}x{heads}: {row['n_parameters']} parameters in {time.perf_counter() - t0:.0f} s, "
          f"final loss {row['train_losses'][-1]:.3f}", flush=True)
    return ref, row["n_parameters"], row["train_seconds"]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--workdir", type=Path, required=True)
    parser.add_argument("--scratch", type=Path, required=True)
    parser.add_argument("--sizes", default="64x3x4,128x4x4", help="d_model x layers x heads, comma separated")
    parser.add_argument("--variants", default="clap,soft_prompt")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--pretrain-only", action="store_true")
    args = parser.parse_args()

    import research.validation_methods as vm

    prepare_scratch(args.workdir, args.scratch)
    sizes = [_size(s) for s in args.sizes.split(",")]
    planners = [planner_of_size(args.scratch / "catalog", args.scratch / "world", s) for s in sizes]
    if args.pretrain_only:
        return
    names = [v for v in args.variants.split(",") if v]
    seeds = [int(s) for s in args.seeds.split(",")]
    for size, (ref, n_params, seconds) in zip(sizes, planners):
        print(f"\n## planner {'x'.join(map(str, size))} ({n_params} parameters, pretrained in {seconds:.0f} s)")
        outputs, roadblocks, wall = vm.run_variants(args.scratch, ref, names, seeds, args.workers)
        vm.print_table(outputs, roadblocks, names, seeds, ref, wall, args.workers)


if __name__ == "__main__":
    main()
