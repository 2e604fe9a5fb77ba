"""One roadblock's training frames, embedded and cached once, and several prompt configurations trained on them in
one batched forward per step.

Several configurations (seeds, lambdas, init scale, lr) train in one batched forward: each step concatenates every
configuration's own mini-batch, each configuration's prompt expanded over its own rows, and sums the
per-configuration losses. A row of the batch never sees another row (attention runs within a sequence), so each loss
depends on its own configuration's prompt only: its gradient, and Adam's elementwise update, are those of the
separate run. Each configuration keeps its own generator, drawn in the same order as a run on its own, so its init
and batch order are the same too (tests/train/test_batched_training.py).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch

from clap.methods.settings import ClapSettings, SettingsError
from clap.planner.backbone import Backbone, BackboneOutput, Embedded

# What every configuration of one batched run must agree on: the prompt shapes and positions, the readout, and the
# number and size of steps (anything else is applied per configuration to its own slice of the batch)
SHARED_FIELDS = ("m", "n", "stage1_epochs", "stage2_epochs", "batch_size", "layer", "stage2_p_a", "mixture")


@dataclass(frozen=True)
class RoadblockInputs:
    """One roadblock's training frames, embedded and their prefix cached once."""

    emb: Embedded
    cache: Any  # the backbone's prefix cache of ``emb``
    future: torch.Tensor  # (N, 8, 3)
    challenging: torch.Tensor  # (N,) bool
    labels: torch.Tensor  # (N,) fine-label codes, 0 = normal

    def __len__(self) -> int:
        return self.future.shape[0]

    def take(self, idx: torch.Tensor) -> tuple[Embedded, Any]:
        return self.emb.select(idx), self.cache.select(idx)


@torch.no_grad()
def prepare(model: Backbone, batch: dict[str, torch.Tensor], future: torch.Tensor, challenging: torch.Tensor,
            labels: torch.Tensor) -> RoadblockInputs:
    emb = model.embed(batch)
    device = emb.prefix.device  # labels and targets live beside the backbone's rows (a GPU's, for a real VLM)
    return RoadblockInputs(emb, model.cache_prefix(emb), future.to(device), challenging.bool().to(device),
                           labels.long().to(device))


def device_of(model: Backbone) -> torch.device:
    """Where the backbone's weights are: tensors the training code makes go there too."""
    return next(model.parameters()).device


@dataclass(frozen=True)
class Config:
    """One prompt configuration of a batched run: its settings and its own random generator."""

    settings: ClapSettings
    generator: torch.Generator

    @classmethod
    def of(cls, settings: ClapSettings) -> "Config":
        return cls(settings, torch.Generator().manual_seed(settings.seed))


def check_batchable(settings: list[ClapSettings], fields: tuple[str, ...] = SHARED_FIELDS) -> None:
    if not settings:
        raise SettingsError("at least one configuration is needed")
    first = settings[0]
    for s in settings[1:]:
        differing = [f for f in fields if getattr(s, f) != getattr(first, f)]
        if differing:
            raise SettingsError(f"configurations trained in one batch must share {differing}")


def init_prompt(rows: int, model: Backbone, config: Config) -> torch.nn.Parameter:
    """(1, rows, d) rows drawn from N(0, init_scale^2) with the configuration's generator (a CPU generator, so a
    seed gives the same rows on every device)."""
    x = torch.randn(1, rows, model.d_model, generator=config.generator).to(device_of(model))
    return torch.nn.Parameter(x * config.settings.init_scale)


def adam(params: list[torch.nn.Parameter | list[torch.nn.Parameter]], configs: list[Config]) -> torch.optim.Adam:
    # one group per configuration (its prompt, or its prompt and mixture), so each keeps its own lr; Adam's update is
    # elementwise, so grouping changes nothing
    return torch.optim.Adam([{"params": p if isinstance(p, list) else [p], "lr": c.settings.lr}
                             for p, c in zip(params, configs)])


def joint_batches(n: int, size: int, configs: list[Config]) -> Iterator[list[torch.Tensor]]:
    """Per step, each configuration's mini-batch indices: one permutation per epoch from its own generator, drawn
    when the epoch starts as in a run on its own."""
    orders = [torch.randperm(n, generator=c.generator) for c in configs]
    for start in range(0, n, size):
        yield [order[start:start + size] for order in orders]


def stacked(idx_per_config: list[torch.Tensor]) -> torch.Tensor:
    return idx_per_config[0] if len(idx_per_config) == 1 else torch.cat(idx_per_config)


def per_row(prompts: list[torch.Tensor], rows_per_config: int) -> torch.Tensor:
    """Each configuration's (1, r, d) prompt over its own rows of the stacked batch; one stays (1, r, d) and is
    broadcast by the backbone, exactly the single-configuration graph."""
    if len(prompts) == 1:
        return prompts[0]
    return torch.cat([p.expand(rows_per_config, *p.shape[1:]) for p in prompts])


def summed(losses: list[torch.Tensor]) -> torch.Tensor:
    # not sum(): no leading 0 + loss, so one configuration's graph is exactly the single run's
    total = losses[0]
    for loss in losses[1:]:
        total = total + loss
    return total


def run_on(model: Backbone, inputs: RoadblockInputs, idx: torch.Tensor, prompts: list[torch.Tensor], layer: int,
           dropped: tuple[int, ...] = (), use_cache: bool = True, readout_only: bool = False,
           prompt_readout: bool = False) -> BackboneOutput:
    """The backbone on training frames ``idx`` with ``prompts``, from their cached prefix (or, with
    ``use_cache=False``, the full sequence: tests compare the two)."""
    emb, cache = inputs.take(idx)
    return model.run(emb, prompts, layer=layer, dropped_prompts=dropped, cache=cache if use_cache else None,
                     readout_only=readout_only, prompt_readout=prompt_readout)


def trajectory_ade(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """(B,) mean (x, y) error over the waypoints: L_plan's per-frame term."""
    return torch.linalg.norm(pred[..., :2] - gt[..., :2], dim=-1).mean(dim=-1)


@torch.no_grad()
def frozen_outputs(model: Backbone, inputs: RoadblockInputs, layer: int) -> BackboneOutput:
    """The frozen backbone on every training frame, with no prompt at all."""
    return run_on(model, inputs, torch.arange(len(inputs)), [], layer)
