"""What the per-roadblock validation scripts share: the demo catalog's planner, the research partition and
validation split, and one roadblock's train-role and held-out (val-role) frames, embedded and cached."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class ValidationSetup:
    catalog: object  # clap.catalog.Catalog
    planner: object  # clap.planner.artifacts.PlannerRef
    model: object  # the frozen reference planner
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
        """(train role, held-out traversal) of one roadblock as clap.train.stages.RoadblockInputs."""
        import numpy as np

        from clap.train.frames import load_frames
        from clap.train.stages import prepare

        out = []
        for which in ("train", "eval"):
            frames = load_frames(self.catalog, self.planner.config, self.partition_version, [roadblock], which,
                                 "train", self.validation_version)
            idx = np.arange(len(frames))
            challenging, labels = frames.torch_labels(idx)
            out.append(prepare(self.model, frames.data.batch(idx), frames.data.future, challenging, labels))
        return tuple(out)


def validation_setup(workdir: Path) -> ValidationSetup:
    """The newest planner of ``workdir``'s catalog and the oracle partition's validation split (written once,
    reused after), with the roadblocks that have a held-out traversal. Test frames are never read."""
    from clap.catalog import Catalog
    from clap.planner.artifacts import latest_planner, load_planner
    from clap.train.frames import read_partition, roadblocks_of
    from clap.train.partition import write_oracle_partition, write_validation_split

    catalog = Catalog(workdir / "catalog")
    planner = latest_planner(catalog)
    pv = write_oracle_partition(catalog, workdir / "world" / "oracle" / "labels.parquet", "research")
    vv = write_validation_split(catalog, pv, "research")
    return ValidationSetup(catalog, planner, load_planner(catalog, planner), pv, vv,
                           roadblocks_of(read_partition(catalog, pv)))


def clap_settings(seed: int):
    """`clap`'s settings as the presets ship them, at ``seed``."""
    import dataclasses

    from clap.train.presets import METHOD_SPECS
    from clap.train.settings import ClapSettings

    return dataclasses.replace(METHOD_SPECS["clap"].settings(ClapSettings()), seed=seed)
