"""Stage 1, contrastive direction discovery: P_A trained with SupCon on h(P_A), then d* from the challenging residuals.

Readout (research/journal.md): h = mean over the suffix rows (every row after P_B) of the output of block
``settings.layer``. "h(P_A) without P_B" is the forward with P_B left out and every position id kept, which equals
masking P_B's columns (tests/planner/test_planner.py). The frames' visual rows never depend on the prompts, so every step
runs from the roadblock's prefix cache.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from clap.planner.backbone import Backbone
from clap.train.batching import (Config, RoadblockInputs, adam, check_batchable, device_of, joint_batches, per_row,
                                 run_on, stacked, summed)
from clap.train.supcon import supcon_loss

# (model, inputs, P_As, configs, per-configuration mini-batch indices) -> each configuration's loss
Stage1Step = Callable[[Backbone, RoadblockInputs, list[torch.Tensor], list[Config], list[torch.Tensor]],
                      list[torch.Tensor]]


def supcon_step(model: Backbone, inputs: RoadblockInputs, p_as: list[torch.Tensor], configs: list[Config],
                idx_per_config: list[torch.Tensor], use_cache: bool = True) -> list[torch.Tensor]:
    """Each configuration's SupCon loss on h(P_A) over its own mini-batch, from one forward over all of them (P_B's
    rows reserved but left out). ``use_cache=False`` runs the full sequence (tests compare the two)."""
    shared = configs[0].settings
    rows = len(idx_per_config[0])
    slot_b = torch.zeros(1, shared.n, model.d_model, device=device_of(model))
    out = run_on(model, inputs, stacked(idx_per_config), [per_row(p_as, rows), slot_b], shared.layer, dropped=(1,),
                 use_cache=use_cache, readout_only=True)
    # SupCon contrasts frames within one configuration's batch only, never across configurations
    return [supcon_loss(h_c, inputs.challenging[idx], inputs.labels[idx], c.settings.tau, c.settings.supcon_lambda)
            for h_c, idx, c in zip(out.readout.split(rows), idx_per_config, configs)]


def train_stage1(model: Backbone, inputs: RoadblockInputs, configs: list[Config], p_as: list[torch.nn.Parameter],
                 step: Stage1Step = supcon_step) -> tuple[list[torch.Tensor], list[list[float]]]:
    """Train each configuration's P_A from its initial rows ``p_as`` (1, m, d), one batched forward per step;
    returns the trained P_As and each configuration's per-epoch loss."""
    check_batchable([c.settings for c in configs])
    shared = configs[0].settings
    opt = adam(p_as, configs)
    losses: list[list[float]] = [[] for _ in configs]
    for _ in range(shared.stage1_epochs):
        totals, count = [0.0] * len(configs), 0
        for idx_per_config in joint_batches(len(inputs), shared.batch_size, configs):
            rows = len(idx_per_config[0])
            per_config = step(model, inputs, p_as, configs, idx_per_config)
            opt.zero_grad(set_to_none=True)
            summed(per_config).backward()
            opt.step()
            totals = [t + loss.item() * rows for t, loss in zip(totals, per_config)]
            count += rows
        for log, t in zip(losses, totals):
            log.append(t / count)
    return [p.detach() for p in p_as], losses


@torch.no_grad()
def readouts_without_p_b(model: Backbone, inputs: RoadblockInputs, p_as: list[torch.Tensor],
                         configs: list[Config]) -> list[torch.Tensor]:
    """Each configuration's (N, d) h(P_A) with P_B left out (positions kept) on every training frame, in one
    forward."""
    shared = configs[0].settings
    n = len(inputs)
    idx = torch.arange(n)
    slot_b = torch.zeros(1, shared.n, model.d_model, device=device_of(model))
    h = run_on(model, inputs, idx if len(p_as) == 1 else idx.repeat(len(p_as)), [per_row(p_as, n), slot_b],
               shared.layer, dropped=(1,), readout_only=True).readout
    return list(h.split(n))


def directions(h: torch.Tensor, challenging: torch.Tensor, k: int) -> torch.Tensor:
    """(k, d) top-k right singular vectors of the challenging residuals against the normal mean, signs fixed
    so that the challenging residuals project positively on each (SVD signs are arbitrary)."""
    if challenging.all() or not challenging.any():
        raise ValueError("directions need both challenging and normal frames")
    residual = h[challenging] - h[~challenging].mean(dim=0)
    _, _, vh = torch.linalg.svd(residual, full_matrices=False)
    d = vh[:k].clone()
    sign = torch.sign((residual @ d.T).mean(dim=0))
    sign[sign == 0] = 1.0
    return d * sign[:, None]


def random_directions(k: int, dim: int, gen: torch.Generator, device: torch.device | None = None) -> torch.Tensor:
    """(k, dim) random orthonormal directions: the random-d* ablation (drawn on the CPU generator)."""
    q, _ = torch.linalg.qr(torch.randn(dim, k, generator=gen))
    return q.T.contiguous().to(device or "cpu")
