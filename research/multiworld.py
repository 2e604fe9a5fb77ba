"""A research round over several worlds: variants trained on each world's validation train role, scored on its
held-out traversal, summarised as the mean over worlds with the spread beside it (research/journal.md, issue 15).

Every world comes from research/worlds.py (built and cached once). All (world, variant, roadblock, seed) jobs share
one pool of worker processes. Per world the ratios are frame-weighted ADE against that world's frozen planner; the
summary gives their mean over worlds, min-max and the worst world, for hard frames, normal frames, and the normal
frames just before and after an event. Every job's rows go to OUT.jsonl as well, so a later analysis needs no rerun.
Test frames are never read.

Usage: python -m research.multiworld --root DIR --variants NAME[,NAME...] [--worlds 1,2,3,4] [--seeds 0] [--out F]
                                     [--also EARLIER.jsonl --compare NAME,...]   (earlier rounds' rows beside these)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from research.worlds import DEV_WORLDS, planner_of, world_dir

SUMMARY = (("hard", ("hard",)), ("normal", ("normal",)), ("next to an event", ("normal_before", "normal_after")))


def world_inputs(root: Path, seed: int):
    """(catalog root, planner, partition version, validation version, roadblocks) of world ``seed``."""
    from clap.catalog import Catalog
    from clap.partition.frames import read_partition, roadblocks_of
    from clap.partition.oracle import write_oracle_partition, write_validation_split

    out = world_dir(root, seed)
    catalog = Catalog(str(out / "catalog"))
    pv = write_oracle_partition(catalog, out / "world" / "oracle" / "labels.parquet", "research")
    vv = write_validation_split(catalog, pv, "research")
    return str(out / "catalog"), planner_of(root, seed), pv, vv, roadblocks_of(read_partition(catalog, pv))


def run_or_frozen(args):
    """One job; where a recipe cannot train a roadblock (d* needs normal training frames and the train role has
    none), the roadblock keeps the frozen planner, as a deployment would, and says so."""
    from research.validation_methods import _run

    from clap.jobs.run import OneClassError

    try:
        return _run(args)
    except OneClassError as e:
        cat, planner, rb, name, seed, pv, vv, rbs = args
        print(f"  {rb} {name} seed {seed}: not trainable ({e}); frozen there", flush=True)
        return _run((cat, planner, rb, "frozen", 0, pv, vv, rbs))


def run_round(root: Path, worlds: list[int], names: list[str], seeds: list[int], workers: int = 2):
    """Returns ({(world, variant, roadblock, seed): (JobResult, seconds)}, {world: roadblocks}, wall seconds)."""
    from research.validation_methods import VARIANTS, variant_settings

    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; research.validation_methods --list shows them")
    for name in names:
        variant_settings(name)  # fails here, before any job
    work, keys, roadblocks = [], [], {}
    for w in worlds:
        cat, planner, pv, vv, rbs = world_inputs(root, w)
        roadblocks[w] = rbs
        for name, s in [("frozen", 0)] + [(n, s) for n in names for s in seeds]:
            for rb in rbs:
                work.append((cat, planner, rb, name, s, pv, vv, rbs))
                keys.append((w, name, rb, s))
    t0 = time.perf_counter()
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        outputs = {}
        for i, (key, out) in enumerate(zip(keys, pool.map(run_or_frozen, work)), 1):
            outputs[key] = out
            print(f"  [{i}/{len(work)}] world {key[0]} {key[1]} {key[2]} seed {key[3]}: {out[1]:.0f} s", flush=True)
    return outputs, roadblocks, time.perf_counter() - t0


def weighted(outputs, world: int, name: str, rbs: list[str], seed: int, subsets: tuple[str, ...]) -> float:
    rows = [r for rb in rbs for r in outputs[(world, name, rb, seed)][0].rows if r.subset in subsets]
    n = sum(r.n_frames for r in rows)
    return sum(r.ade * r.n_frames for r in rows) / n if n else float("nan")


def ratios(outputs, roadblocks, name: str, seeds: list[int], subsets: tuple[str, ...]) -> dict[int, float]:
    """World -> the variant's frame-weighted ADE over frozen's on ``subsets``, mean over prompt seeds."""
    return {w: float(np.mean([weighted(outputs, w, name, rbs, s, subsets) for s in seeds]))
            / weighted(outputs, w, "frozen", rbs, 0, subsets) for w, rbs in roadblocks.items()}


def spread_cell(per_world: dict[int, float]) -> str:
    """A ratio's mean over worlds, its min-max and the worst world, as one table cell."""
    worst = max(per_world, key=per_world.get)
    values = list(per_world.values())
    return f"{np.mean(values):.3f}x ({min(values):.2f}-{max(values):.2f}, {worst})"


def print_summary(outputs, roadblocks, names: list[str], seeds: list[int], wall: float) -> None:
    worlds = list(roadblocks)
    print(f"\n{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.node()}, {os.cpu_count()} cores; worlds "
          f"{worlds}, prompt seeds {seeds}; {len(outputs)} jobs in {wall:.0f} s")
    print("\n| variant | " + " | ".join(f"{label}: mean (min-max, worst world)" for label, _ in SUMMARY)
          + " | " + " | ".join(f"world {w} hard / normal" for w in worlds) + " |")
    print("|---|" + "---|" * (len(SUMMARY) + len(worlds)))
    for name in names:
        cells = []
        for _, subsets in SUMMARY:
            cells.append(spread_cell(ratios(outputs, roadblocks, name, seeds, subsets)))
        hard, norm = (ratios(outputs, roadblocks, name, seeds, s) for s in (("hard",), ("normal",)))
        cells += [f"{hard[w]:.2f} / {norm[w]:.2f}" for w in worlds]
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
    print("\nper roadblock, hard vs frozen (mean over prompt seeds), one column per world:")
    rbs = sorted({rb for v in roadblocks.values() for rb in v})
    for name in names:
        for rb in rbs:
            cells = []
            for w in worlds:
                if rb not in roadblocks[w]:
                    cells.append("-")
                    continue
                f = weighted(outputs, w, "frozen", [rb], 0, ("hard",))
                cells.append(f"{np.mean([weighted(outputs, w, name, [rb], s, ('hard',)) for s in seeds]) / f:.2f}")
            print(f"  {name} {rb}: " + " ".join(cells))


@dataclasses.dataclass(frozen=True)
class SavedJob:
    """A job's rows as an earlier round saved them (the summary reads ``rows`` only)."""

    rows: tuple


def load_rows(path: Path, names: list[str]) -> dict:
    """{(world, variant, roadblock, seed): (SavedJob, seconds)} of ``names`` from a file ``save_rows`` wrote."""
    from clap.evaluate.subsets import SubsetRow

    fields = [f.name for f in dataclasses.fields(SubsetRow)]
    jobs: dict = {}
    for line in Path(path).read_text().splitlines():
        r = json.loads(line)
        if r["variant"] in names:
            key = (r["world"], r["variant"], r["roadblock"], r["seed"])
            rows, _ = jobs.get(key, ((), 0.0))
            jobs[key] = (rows + (SubsetRow(**{f: r[f] for f in fields}),), r["seconds"])
    return {k: (SavedJob(rows), sec) for k, (rows, sec) in jobs.items()}


def save_rows(path: Path, outputs) -> None:
    with open(path, "a") as f:
        for (w, name, rb, s), (result, seconds) in outputs.items():
            for r in result.rows:
                f.write(json.dumps({"world": w, "variant": name, "roadblock": rb, "seed": s, "seconds": seconds,
                                    "n_train": result.n_train_frames, **dataclasses.asdict(r)}) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--worlds", default=",".join(map(str, DEV_WORLDS)))
    parser.add_argument("--variants", required=True)
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="JSON lines of every job's rows (appended)")
    parser.add_argument("--also", type=Path, default=None, help="an earlier round's --out file")
    parser.add_argument("--compare", default="", help="variants of --also to show beside this round's")
    args = parser.parse_args()
    worlds = [int(w) for w in args.worlds.split(",")]
    names = [v for v in args.variants.split(",") if v]
    seeds = [int(s) for s in args.seeds.split(",")]
    outputs, roadblocks, wall = run_round(args.root, worlds, names, seeds, args.workers)
    if args.out:
        save_rows(args.out, outputs)
    earlier = [v for v in args.compare.split(",") if v]
    if args.also and earlier:
        loaded = {k: v for k, v in load_rows(args.also, earlier).items() if k[0] in roadblocks}
        missing = [v for v in earlier if not any(k[1] == v for k in loaded)]
        if missing:
            print(f"not in {args.also}: {', '.join(missing)}")
        earlier = [v for v in earlier if v not in missing]
        outputs.update(loaded)
    print_summary(outputs, roadblocks, earlier + names, seeds, wall)


if __name__ == "__main__":
    main()
