"""What the per-roadblock validation scripts share: the demo catalog's planner, the research partition and
validation split, and one roadblock's train-role and held-out (val-role) frames, embedded and cached."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class ValidationSetup:
    catalog: object  # clap.catalog.Catalog
    planner: object  # clap.planner.artifacts.PlannerRef
    model: object  # the frozen backbone (clap.planner.loading)
    partition_version: int
    validation_version: int
    roadblocks: list[str]

    def header(self, what: str) -> str:
        """The line every validation table starts with: when, where, which planner, and what it shows."""
        import os
        import platform
        from datetime import datetime, timezone

        return (f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.node()}, {os.cpu_count()} cores; "
                f"planner {self.planner.backbone_hash}; {what}")

    def inputs(self, roadblock: str):
        """(train role, held-out traversal) of one roadblock as clap.train.batching.RoadblockInputs."""
        import numpy as np

        from clap.partition.frames import load_frames
        from clap.train.batching import prepare

        out = []
        for which in ("train", "eval"):
            frames = load_frames(self.catalog, self.model.cameras, self.partition_version, [roadblock], which,
                                 "validation", self.validation_version)
            idx = np.arange(len(frames))
            challenging, labels = frames.torch_labels(idx)
            out.append(prepare(self.model, self.model.inputs(frames.data, idx), frames.data.future, challenging,
                               labels))
        return tuple(out)


def validation_setup(workdir: Path) -> ValidationSetup:
    """The newest planner of ``workdir``'s catalog and the oracle partition's validation split (written once,
    reused after), with the roadblocks that have a held-out traversal. Test frames are never read."""
    from clap.catalog import Catalog
    from clap.partition.frames import read_partition, roadblocks_of
    from clap.partition.oracle import write_oracle_partition, write_validation_split
    from clap.planner.artifacts import latest_planner
    from clap.planner.loading import load_backbone

    catalog = Catalog(workdir / "catalog")
    planner = latest_planner(catalog)
    pv = write_oracle_partition(catalog, workdir / "world" / "oracle" / "labels.parquet", "research")
    vv = write_validation_split(catalog, pv, "research")
    return ValidationSetup(catalog, planner, load_backbone(catalog, planner), pv, vv,
                           roadblocks_of(read_partition(catalog, pv)))


def clap_settings(seed: int):
    """`clap`'s settings as the registry ships them, at ``seed``, as research settings (every research knob off)."""
    import dataclasses

    from clap.methods.registry import METHODS
    from research.engine import ResearchSettings

    return dataclasses.replace(METHODS["clap"].settings(ResearchSettings()), seed=seed)


def pooled(results: dict, roadblocks: list[str], key: str, j: int, counts: dict[str, int]) -> float:
    """Frame-weighted mean over roadblocks of ``results[rb][key][j]`` (a per-roadblock mean), weighted by
    ``counts[rb]``; roadblocks with no frames of that kind are left out."""
    pairs = [(results[rb][key][j], counts[rb]) for rb in roadblocks if counts[rb]]
    return sum(v * c for v, c in pairs) / sum(c for _, c in pairs)


def per_roadblock(workdir: Path, one, extra: tuple, workers: int = 2):
    """Run ``one((catalog root, planner, roadblock, *extra, partition version, validation version))`` for every
    roadblock in ``workers`` processes; ``one`` returns (roadblock, results with "n_hard" and "n_normal").
    Returns (setup, results keyed by roadblock, hard-frame counts, normal-frame counts, wall seconds)."""
    import multiprocessing
    import time
    from concurrent.futures import ProcessPoolExecutor

    setup = validation_setup(workdir)
    work = [(str(workdir / "catalog"), setup.planner, rb, *extra, setup.partition_version, setup.validation_version)
            for rb in setup.roadblocks]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        results = dict(pool.map(one, work))
    n_hard = {rb: results[rb]["n_hard"] for rb in setup.roadblocks}
    n_normal = {rb: results[rb]["n_normal"] for rb in setup.roadblocks}
    return setup, results, n_hard, n_normal, time.perf_counter() - t0
