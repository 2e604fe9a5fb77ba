"""Does the partition matter? `clap` trained on the oracle's, the kinematic labeler's and a shuffled partition.

The shuffled partition keeps the kinematic partition's number of challenging frames in every roadblock and split
but draws which frames at random (seeded), with fine labels drawn from the kinematic partition's: a partition that
carries no information about where the planner fails. Every run is scored on the validation split's held-out
traversal with the oracle's labels (the validation protocol: no test frame is read).

Usage: python -m research.partition_control --workdir DIR [--seeds 1]   (DIR: a finished
       `python -m benchmarks.partition_pipeline --workdir DIR`, whose catalog holds the kinematic partition)
"""

from __future__ import annotations

import argparse
import os
import platform
from datetime import datetime, timezone
from pathlib import Path

import numpy as np


def shuffled(partition, seed: int):
    """The kinematic partition's rows with its challenging frames moved at random inside each roadblock and split."""
    rng = np.random.default_rng(seed)
    out = partition.copy()
    out["is_challenging"] = False
    out["fine_label"] = None
    labels = partition.fine_label[partition.is_challenging].tolist()
    for _, g in partition.groupby(["roadblock_id", "split"]):
        k = int(g.is_challenging.sum())
        if k:
            pick = rng.choice(g.index.to_numpy(), size=k, replace=False)
            out.loc[pick, "is_challenging"] = True
            out.loc[pick, "fine_label"] = rng.choice(labels, size=k).tolist()
    out["source"] = "shuffled"
    return out


def main(argv: list[str] | None = None) -> None:
    from benchmarks.partition_pipeline import quiet_prefect_env

    quiet_prefect_env()
    parser = argparse.ArgumentParser()
    parser.add_argument("--workdir", type=Path, required=True)
    parser.add_argument("--seeds", type=int, default=1)
    args = parser.parse_args(argv)

    import pyarrow as pa

    from benchmarks.partition_pipeline import hard_normal
    from clap.catalog import Catalog, Lineage
    from clap.evaluate.summary import read_evaluation
    from clap.methods.settings import ClapSettings
    from clap.planner.artifacts import latest_planner
    from flows.train import clap_flow

    catalog = str(args.workdir / "catalog")
    world = args.workdir / "world"
    cat = Catalog(catalog)
    planner = latest_planner(cat)
    part = cat.read_table("partition").to_pandas()
    control = shuffled(part[part.source == "kinematic"].reset_index(drop=True), seed=0)
    previous = cat.latest_commit_for("partition", {"source": "shuffled"})
    if previous is None:
        cat.write_table("partition", pa.Table.from_pandas(control, preserve_index=False),
                        Lineage(producer="research.partition_control", code_version="research", config_hash="seed0",
                                content_key="shuffled-seed0", partition={"source": "shuffled"}),
                        replace_where={"source": "shuffled"})
    seeds = tuple(range(args.seeds))
    rows = {}
    for source in ("oracle", "kinematic", "shuffled"):
        version = cat.latest_commit_for("partition", {"source": source}).version
        clap_flow(catalog, planner, str(world / "oracle" / "labels.parquet"),
                  str(world / "maps" / "roadblocks.geojson"), ("frozen", "clap"), seeds, ClapSettings(),
                  protocol="validation", labels=source, eval_labels="oracle",
                  label_partition_version=version if source != "oracle" else None, show_progress=False)
        ev = read_evaluation(cat, "val", planner.backbone_hash, source, "oracle")
        frozen, clap = hard_normal(ev, "frozen"), hard_normal(ev, "clap")
        rows[source] = (clap[0] / frozen[0], clap[1] / frozen[1])
    print(f"\n{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.node()}, {os.cpu_count()} cores; planner "
          f"{planner.backbone_hash}, {len(seeds)} seed(s), validation split (held-out traversal), oracle labels")
    print("| clap trained on | hard vs frozen | normal vs frozen |\n|---|---|---|")
    for source, (hard, normal) in rows.items():
        print(f"| {source} | {hard:.3f}x | {normal:.3f}x |")


if __name__ == "__main__":
    main()
