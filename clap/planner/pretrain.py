"""Pretraining the reference planner on the ``pretrain`` split, then freezing it as a catalog artefact."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

from clap.catalog import Catalog, Lineage
from clap.hashing import stable_hash
from clap.planner.artifacts import PlannerRef, save_planner
from clap.planner.data import load_split, scene_words
from clap.planner.reference import PlannerConfig, ReferencePlanner, count_parameters
from clap.planner.train import TrainSettings, train


@dataclass(frozen=True, slots=True)
class PlannerSettings:
    config: PlannerConfig = PlannerConfig()
    pretrain: TrainSettings = TrainSettings()
    finetune: TrainSettings = TrainSettings(epochs=30, lr=5e-4, hint_rate=0.0)


def lineage_of(producer: str, catalog: Catalog, code: str, config_hash: str, inputs: tuple[str, ...],
               **extra) -> Lineage:
    return Lineage(producer=producer, code_version=code, config_hash=config_hash,
                   inputs={name: catalog.version(name) for name in inputs}, extra=extra)


def training_machine() -> dict:
    """What trained the weights: the same seed and data give other weights where torch dispatches to other CPU
    kernels (AVX2 against the default ones gave two hashes on one machine, docs/benchmarks.md)."""
    import torch

    return {"torch_version": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "torch_threads": torch.get_num_threads()}


def pretrain_planner(catalog: Catalog, geofence: str | Path, settings: PlannerSettings, code: str,
                     show_progress: bool | None = None) -> PlannerRef:
    import torch

    data = load_split(catalog, "pretrain", settings.config.cameras, show_progress=show_progress)
    torch.manual_seed(settings.pretrain.seed)
    model = ReferencePlanner(settings.config)
    t0 = time.perf_counter()
    losses = train(model, data, settings.pretrain, scene_words(geofence), "pretrain planner", show_progress)
    seconds = time.perf_counter() - t0
    config_hash = stable_hash(dataclasses.asdict(settings))
    lineage = lineage_of("tasks.planner.pretrain", catalog, code, config_hash, ("samples", "frames"),
                         n_samples=len(data), **training_machine())
    return save_planner(catalog, "reference", model.state_dict(), model.cfg.to_dict(), model.weights_hash(),
                        count_parameters(model), dataclasses.asdict(settings.pretrain), "pretrain", losses, seconds,
                        lineage, name="reference")
