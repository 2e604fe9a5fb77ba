"""Stage 2, directionally regularised prompt optimisation: L = L_plan + lambda_dir L_dir + lambda_reg L_reg.

- L_plan: mean ADE over the challenging frames (or, with ``plan_frames="all"``, every frame of stage 2);
- L_dir = -mean over challenging frames of <h(P_A, P_B) - h(P_A), d*> summed over the k directions (or a hinge at
  ``dir_margin``);
- L_reg = mean over normal frames of ||h(P_A, P_B) - h(P_A)||^2.

h(P_A) is computed once before the first step (P_A is frozen here). Every step runs from the roadblock's prefix
cache; with a frozen P_A on a backbone with ``Capability.PREFIX_EXTENSION`` its rows are cached with the prefix
too, so a step computes only the trained prompt and the suffix (equal to the full forward within float rounding,
tests/train/test_batched_training.py). The trained prompt may be conditioned on the frame (a mixture of basis prompts,
clap/prompting/mixture.py), which stage 2 trains with it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from clap.methods.settings import ClapSettings
from clap.planner.backbone import Backbone, BackboneOutput, Capability, Embedded
from clap.prompting.mixture import mixed_prompt
from clap.train.batching import (Config, RoadblockInputs, adam, check_batchable, frozen_outputs, joint_batches, per_row,
                                 run_on, stacked, summed, trajectory_ade)
from clap.train.stage1 import readouts_without_p_b


@dataclass(frozen=True)
class Stage2Config:
    """One configuration's stage 2: what it trains from and what it holds fixed."""

    config: Config
    init: torch.Tensor  # (1, r, d) the trained prompt's starting rows
    p_a: torch.Tensor | None = None  # frozen P_A spliced before it; None: the trained prompt stands alone
    d_star: torch.Tensor | None = None  # (k, d); None: no L_dir
    lambda_dir: float = 0.0
    lambda_reg: float = 0.0
    # (N, d) what L_dir and L_reg compare against: h(P_A) without P_B; None: computed here (with no P_A, the frozen
    # backbone's readout, so the soft prompt's terms compare with the planner as it stands)
    h_ref: torch.Tensor | None = None
    mask: torch.Tensor | None = None  # (N,) the training frames the terms average over (None: all)
    mixture_features: torch.Tensor | None = None  # (N, d_f) what a frame-conditioned prompt reads (None: constant)

    @property
    def settings(self) -> ClapSettings:
        return self.config.settings

    @property
    def generator(self) -> torch.Generator:
        return self.config.generator


@dataclass(frozen=True)
class TrainedMixture:
    """One configuration's trained mixture weights and basis prompts, and the standardisation of what they read."""

    weight: torch.Tensor  # (d_f, K)
    basis: torch.Tensor  # (K, r, d)
    mean: torch.Tensor  # (d_f,)
    std: torch.Tensor  # (d_f,)


@dataclass(frozen=True)
class Stage2State:
    """What the steps of one batched stage 2 read: the trained tensors and what is fixed before the first step."""

    prompts: list[torch.nn.Parameter]
    # per configuration (weight (d_f, K), basis (K, r, d)), and the standardised features they read; None: constant
    mixtures: list[tuple[torch.nn.Parameter, torch.nn.Parameter]] | None
    z: list[torch.Tensor] | None
    h_refs: list[torch.Tensor]
    # the prefix followed by each configuration's frozen P_A, cached as one longer prefix (row c * N + i holds
    # configuration c's frame i); None: only the prefix is cached and P_A's rows are recomputed every step
    through_p_a: Any = None


@dataclass(frozen=True)
class Stage2Terms:
    total: torch.Tensor
    plan: torch.Tensor
    direction: torch.Tensor
    reg: torch.Tensor


@dataclass(frozen=True)
class Stage2Losses:
    """Per-epoch means of each term over the frames it averages over (the total: over the steps' batches)."""

    total: list[float]
    plan: list[float]
    direction: list[float]
    reg: list[float]


# (model, inputs, state, configs, per-configuration mini-batch indices) -> each configuration's terms
Stage2Step = Callable[[Backbone, RoadblockInputs, Stage2State, list[Stage2Config], list[torch.Tensor]],
                      list[Stage2Terms]]


def term_frames(inputs: RoadblockInputs, idx: torch.Tensor, config: Stage2Config
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The frames of mini-batch ``idx`` each term averages over: L_plan's, the hard ones (L_dir) and the normal ones
    (L_reg), all within the configuration's mask."""
    ch = inputs.challenging[idx]
    keep = torch.ones_like(ch) if config.mask is None else config.mask[idx]
    hard, normal = ch & keep, ~ch & keep
    return (keep if config.settings.plan_frames == "all" else hard), hard, normal


def stage2_terms(trajectory: torch.Tensor, h: torch.Tensor, h_ref: torch.Tensor, idx: torch.Tensor,
                 inputs: RoadblockInputs, config: Stage2Config) -> Stage2Terms:
    """One configuration's terms on its own mini-batch ``idx`` (its rows of the batched forward): every mean runs
    over that configuration's frames only."""
    settings = config.settings
    planned, hard, normal = term_frames(inputs, idx, config)
    ade = trajectory_ade(trajectory, inputs.future[idx])
    l_plan = ade[planned].mean() if planned.any() else ade.sum() * 0
    if settings.normalise_h:
        h, h_ref = F.normalize(h, dim=-1), F.normalize(h_ref, dim=-1)
    dh = h - h_ref
    if config.d_star is not None and hard.any():
        projection = (dh[hard] @ config.d_star.T).sum(dim=1)
        l_dir = (-projection if settings.dir_margin is None else F.relu(settings.dir_margin - projection)).mean()
    else:
        l_dir = dh.sum() * 0
    l_reg = dh[normal].square().sum(dim=1).mean() if normal.any() else dh.sum() * 0
    return Stage2Terms(l_plan + config.lambda_dir * l_dir + config.lambda_reg * l_reg, l_plan, l_dir, l_reg)


def trained_rows(state: Stage2State, idx_per_config: list[torch.Tensor]) -> torch.Tensor:
    """The trained prompt's rows over the stacked batch: each configuration's constant prompt, or its prompt plus
    each frame's mixture of its basis prompts."""
    if state.mixtures is None:
        return per_row(state.prompts, len(idx_per_config[0]))
    return torch.cat([mixed_prompt(p, w, basis, z_c[i])
                      for p, (w, basis), z_c, i in zip(state.prompts, state.mixtures, state.z, idx_per_config)])


def stage2_forward(model: Backbone, inputs: RoadblockInputs, state: Stage2State, configs: list[Stage2Config],
                   idx_per_config: list[torch.Tensor], use_cache: bool = True) -> BackboneOutput:
    """One batched forward over every configuration's mini-batch. ``use_cache=False`` runs the full sequence (tests
    compare the two)."""
    b = len(idx_per_config[0])
    idx = stacked(idx_per_config)
    trained = trained_rows(state, idx_per_config)
    p_as = [c.p_a for c in configs]
    layer = configs[0].settings.layer
    if use_cache and p_as[0] is not None and state.through_p_a is not None:
        n = len(inputs)
        cached_rows = stacked([c * n + i for c, i in enumerate(idx_per_config)])
        emb, _ = inputs.take(idx)
        return model.run(emb, [trained], layer=layer, cache=state.through_p_a.select(cached_rows))
    prompts = [trained] if p_as[0] is None else [per_row(p_as, b), trained]
    return run_on(model, inputs, idx, prompts, layer, use_cache=use_cache)


def stage2_step(model: Backbone, inputs: RoadblockInputs, state: Stage2State, configs: list[Stage2Config],
                idx_per_config: list[torch.Tensor], use_cache: bool = True) -> list[Stage2Terms]:
    """Each configuration's terms on its own mini-batch, from one forward over all of them."""
    b = len(idx_per_config[0])
    out = stage2_forward(model, inputs, state, configs, idx_per_config, use_cache)
    return [stage2_terms(traj, h, h_ref[i], i, inputs, c)
            for traj, h, h_ref, i, c in zip(out.trajectory.split(b), out.readout.split(b), state.h_refs,
                                            idx_per_config, configs)]


def _cache_through_p_a(model: Backbone, inputs: RoadblockInputs, p_as: list[torch.Tensor]) -> Any:
    """The prefix followed by each configuration's P_A, cached as one longer prefix (its ``visual`` then also
    averages P_A's rows; stage 2 never reads it)."""
    n, e, n_configs = len(inputs), inputs.emb, len(p_as)
    rows = torch.cat([e.prefix.repeat(n_configs, 1, 1), torch.cat([p.expand(n, -1, -1) for p in p_as])], dim=1)
    with torch.no_grad():
        return model.cache_prefix(Embedded(rows, e.suffix.repeat(n_configs, 1, 1), e.n_queries,
                                           e.base.repeat(n_configs, 1, 1)))


def feature_stats(features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std (floored) of the training frames' features, the standardisation a mixture keeps."""
    x = features.detach().float()
    return x.mean(dim=0), x.std(dim=0).clamp_min(1e-6)


def stage2_state(model: Backbone, inputs: RoadblockInputs, configs: list[Stage2Config],
                 cache_p_a: bool = True) -> tuple[Stage2State, list[tuple[torch.Tensor, torch.Tensor]]]:
    """Everything stage 2 fixes before its first step, and the trained tensors at their start: the prompts from
    each configuration's ``init``; with a mixture, its weights at zero (each frame starts with the constant prompt)
    and K basis prompts drawn from the configuration's generator; the h(P_A) references. Also returns each
    configuration's feature standardisation (mean, std)."""
    shared = configs[0].settings
    p_as = [c.p_a for c in configs]
    if any((p is None) != (p_as[0] is None) for p in p_as):
        raise ValueError("configurations trained in one batch must all have a frozen P_A, or none")
    prompts = [c.init if isinstance(c.init, torch.nn.Parameter) else torch.nn.Parameter(c.init) for c in configs]
    h_refs = [c.h_ref for c in configs]
    if any(h is None for h in h_refs):
        if p_as[0] is None:  # a lone prompt: its terms compare with the frozen backbone
            frozen = frozen_outputs(model, inputs, shared.layer).readout
            h_refs = [frozen if h is None else h for h in h_refs]
        else:
            computed = readouts_without_p_b(model, inputs, p_as, [c.config for c in configs])
            h_refs = [c if h is None else h for h, c in zip(h_refs, computed)]
    cacheable = cache_p_a and p_as[0] is not None and Capability.PREFIX_EXTENSION in model.capabilities
    through_p_a = _cache_through_p_a(model, inputs, p_as) if cacheable else None
    mixtures, z, stats = None, None, []
    if shared.mixture is not None:
        if any(c.mixture_features is None for c in configs):
            raise ValueError("a frame-conditioned prompt needs each configuration's mixture_features")
        stats = [feature_stats(c.mixture_features) for c in configs]
        z = [(c.mixture_features.float() - mean) / std for c, (mean, std) in zip(configs, stats)]
        k = shared.mixture.k
        mixtures = [(torch.nn.Parameter(torch.zeros(c.mixture_features.shape[1], k, device=p.device)),
                     torch.nn.Parameter(torch.randn(k, *p.shape[1:], generator=c.generator).to(p.device)
                                        * c.settings.init_scale))
                    for c, p in zip(configs, prompts)]
    return Stage2State(prompts, mixtures, z, h_refs, through_p_a), stats


def train_stage2(model: Backbone, inputs: RoadblockInputs, configs: list[Stage2Config],
                 step: Stage2Step = stage2_step
                 ) -> tuple[list[torch.Tensor], list[Stage2Losses], list[TrainedMixture | None]]:
    """Train each configuration's prompt (and mixture) from its ``init``, one batched forward per step. Returns the
    trained prompts, each configuration's per-epoch losses and its trained mixture (None for a constant prompt)."""
    check_batchable([c.settings for c in configs])
    shared = configs[0].settings
    state, stats = stage2_state(model, inputs, configs)
    params = state.prompts if state.mixtures is None else [[p, *mix] for p, mix in zip(state.prompts, state.mixtures)]
    opt = adam(params, [c.config for c in configs])
    logs = [Stage2Losses([], [], [], []) for _ in configs]
    for _ in range(shared.stage2_epochs):
        # per configuration: weighted sums of (total, L_plan, L_dir, L_reg) and of their weights
        sums = [[0.0] * 4 for _ in configs]
        weights = [[0] * 4 for _ in configs]
        for idx_per_config in joint_batches(len(inputs), shared.batch_size, [c.config for c in configs]):
            per_config = step(model, inputs, state, configs, idx_per_config)
            opt.zero_grad(set_to_none=True)
            summed([terms.total for terms in per_config]).backward()
            opt.step()
            for config_sums, config_weights, terms, idx, c in zip(sums, weights, per_config, idx_per_config,
                                                                   configs):
                # each term is a mean over its own frames of the batch (hard or normal, within the mask), so the
                # epoch's log weights it by their count: a batch with none of them does not dilute the curve. The
                # total stays the per-step objective, weighted by batch size
                counts = [len(idx), *(int(frames.sum()) for frames in term_frames(inputs, idx, c))]
                values = (terms.total, terms.plan, terms.direction, terms.reg)
                for j, (v, w) in enumerate(zip(values, counts)):
                    config_sums[j] += v.item() * w
                    config_weights[j] += w
        for log, config_sums, config_weights in zip(logs, sums, weights):
            for lst, v, w in zip((log.total, log.plan, log.direction, log.reg), config_sums, config_weights):
                lst.append(v / w if w else 0.0)
    records: list[TrainedMixture | None] = [None] * len(configs)
    if state.mixtures is not None:
        records = [TrainedMixture(w.detach(), basis.detach(), mean, std)
                   for (w, basis), (mean, std) in zip(state.mixtures, stats)]
    return [p.detach() for p in state.prompts], logs, records
