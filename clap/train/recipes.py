"""The recipes that train prompts for one roadblock: CLAP as the paper specifies it, its two ablations, and the
unconstrained soft prompt, all on the same frames with the same budget.

A recipe is assembled from parts (``TrainingParts``): how prompt rows start, stage 1's and stage 2's step, how a
gate is fitted and what a frame-conditioned prompt reads. The shipped parts are this package's; research code
passes its own to try a variant without a fork of the recipes.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch

from clap.methods.registry import RECIPES, Recipe
from clap.methods.settings import ClapSettings, SettingsError
from clap.planner.backbone import Backbone
from clap.prompting.features import read_feature, stage1_view
from clap.prompting.gate import Gate
from clap.prompting.mixture import PromptMixture
from clap.prompting.prompt_set import PromptSet
from clap.train.adapter import train_adapter
from clap.train.batching import Config, RoadblockInputs, check_batchable, init_prompt
from clap.train.gate import fit_gate
from clap.train.stage1 import Stage1Step, directions, random_directions, readouts_without_p_b, supcon_step, train_stage1
from clap.train.stage2 import Stage2Config, Stage2Step, stage2_step, train_stage2


@dataclass(frozen=True)
class MixtureRead:
    """What a configuration's frame-conditioned prompt reads, as its stored mixture will read it at deployment."""

    feature: str  # a registered frame feature (clap/prompting/features.py)
    layer: int
    prompt: torch.Tensor | None = None  # the P_A a stage-1 view reads with
    n_reserved: int = 0


def shipped_mixture_read(model: Backbone, inputs: RoadblockInputs, config: Config,
                         p_a: torch.Tensor | None) -> MixtureRead:
    """The shipped mixture's feature (``settings.mixture.feature``), read at the readout block."""
    return MixtureRead(config.settings.mixture.feature, config.settings.layer)


def fit_gate_and_mask(model: Backbone, inputs: RoadblockInputs, config: Config, p_a: torch.Tensor | None,
                      parts: "TrainingParts") -> tuple[Gate, torch.Tensor]:
    """The roadblock's gate on h(P_A), fitted before stage 2, and the training frames it accepts (stage 2's frames).
    A method with no P_A of its own (``p_a=None``: the soft prompt given the same rule) gets one trained by stage 1
    for the gate only.

    A gate that accepts no challenging training frame would leave L_plan and L_dir nothing to train on, and the
    prompt would reach deployment untrained; stage 2 then falls back to every frame (the count in the losses says
    so)."""
    s, rule = config.settings, config.settings.gate
    if p_a is None:
        (p_a,), _ = train_stage1(model, inputs, [config], [parts.init(s.m, model, inputs, config, "p_a")],
                                 parts.stage1_step)
    features = stage1_view(model, inputs.emb, p_a, s.n, s.layer, inputs.cache)
    gate = fit_gate(features, inputs.challenging, "stage1_suffix", l2=rule.l2, layer=s.layer, prompt=p_a,
                    n_reserved=s.n, threshold=rule.threshold)
    mask = gate.probability(features) > rule.threshold
    if not (mask & inputs.challenging).any():
        mask = torch.ones_like(mask)
    return gate, mask


def adapter_gate(model: Backbone, inputs: RoadblockInputs, settings: ClapSettings,
                  parts: "TrainingParts") -> tuple[Gate | None, torch.Tensor | None]:
    """An adapter's gate and the training frames it accepts: the soft prompt's rule (a P_A trained for the gate)."""
    if settings.gate is None:
        return None, None
    return parts.gate(model, inputs, Config.of(settings), None, parts)


def shipped_init(rows: int, model: Backbone, inputs: RoadblockInputs, config: Config, role: str) -> torch.nn.Parameter:
    """Rows drawn from N(0, init_scale^2), whatever their role ("p_a": stage 1's P_A; "p_b": stage 2's trained rows,
    the soft prompt's included)."""
    return init_prompt(rows, model, config)


@dataclass(frozen=True)
class TrainingParts:
    # (rows, model, inputs, config, role) -> the prompt's starting rows
    init: Callable[[int, Backbone, RoadblockInputs, Config, str], torch.nn.Parameter] = shipped_init
    stage1_step: Stage1Step = supcon_step
    stage2_step: Stage2Step = stage2_step
    # (model, inputs, config, P_A or None, parts) -> (gate, stage 2's frames), for a configuration with a gate
    gate: Callable = fit_gate_and_mask
    mixture_read: Callable[[Backbone, RoadblockInputs, Config, "torch.Tensor | None"], MixtureRead] = \
        shipped_mixture_read


SHIPPED = TrainingParts()


def train_method(model: Backbone, inputs: RoadblockInputs, settings: ClapSettings, recipe: Recipe,
                 parts: TrainingParts = SHIPPED) -> PromptSet:
    return train_methods(model, inputs, [settings], recipe, parts)[0]


def train_methods(model: Backbone, inputs: RoadblockInputs, settings_list: list[ClapSettings], recipe: Recipe,
                  parts: TrainingParts = SHIPPED) -> list[PromptSet]:
    """``train_method`` for several configurations at once (e.g. seeds), one batched forward per step.

    The configurations must share ``batching.SHARED_FIELDS`` (shapes, epochs, batch size, readout layer); each
    result equals its own ``train_method`` run within float rounding (tests/train/test_batched_training.py). Each set's
    ``seconds`` is its share of the batched wall time.
    """
    if recipe not in RECIPES:
        raise SettingsError(f"unknown recipe {recipe!r}; expected one of {RECIPES}")
    if recipe == "low_rank_adapter":  # no prompt: each configuration's adapter on its own
        return [train_adapter(model, inputs, s, None, *adapter_gate(model, inputs, s, parts)) for s in settings_list]
    if any(s.adapter is not None for s in settings_list):
        raise SettingsError(f"settings.adapter applies to the low_rank_adapter recipe, not {recipe!r}")
    check_batchable(settings_list)
    if recipe == "soft_prompt" and any(s.stage2_p_a != "frozen" for s in settings_list):
        raise SettingsError("stage2_p_a applies to CLAP's recipes; the soft prompt has no P_A")
    before = model.weights_hash()
    configs = [Config.of(s) for s in settings_list]
    shared = settings_list[0]
    t0 = time.perf_counter()
    losses: list[dict[str, list[float]]] = [{} for _ in configs]
    gates: list[Gate | None] = [None] * len(configs)
    masks: list[torch.Tensor | None] = [None] * len(configs)
    if recipe == "soft_prompt":
        stage1_p_as: list[torch.Tensor | None] = [None] * len(configs)
        for c, config in enumerate(configs):
            if config.settings.gate is not None:
                gates[c], masks[c] = parts.gate(model, inputs, config, None, parts)
        # one prompt of m + n rows on L_plan only, for the stage-2 budget plus stage 1's epochs
        budgets = [Config(dataclasses.replace(c.settings, stage2_epochs=c.settings.stage1_epochs
                                              + c.settings.stage2_epochs), c.generator) for c in configs]
        # a stage-1 mixture feature reads the P_A of the gate fitted before stage 2 (the soft prompt has none else)
        reads = _mixture_reads(model, inputs, parts, configs, [g.prompt if g is not None else None for g in gates])
        stage2 = [Stage2Config(c, parts.init(shared.m + shared.n, model, inputs, c, "p_b"), mask=mask,
                               mixture_features=f)
                  for c, mask, f in zip(budgets, masks, reads.features)]
        d_stars: list[torch.Tensor | None] = [None] * len(configs)
    else:
        if recipe == "clap_paper_no_stage1":
            p_as = [parts.init(shared.m, model, inputs, c, "p_a").detach() for c in configs]
        else:
            p_as, supcon = train_stage1(model, inputs, configs,
                                        [parts.init(shared.m, model, inputs, c, "p_a") for c in configs],
                                        parts.stage1_step)
            for config_losses, log in zip(losses, supcon):
                config_losses["supcon"] = log
        stage1_p_as = list(p_as)
        for c, config in enumerate(configs):
            if config.settings.gate is not None:
                gates[c], masks[c] = parts.gate(model, inputs, config, p_as[c], parts)
        h_refs: list[torch.Tensor | None] = [None] * len(configs)
        if recipe == "clap_paper_no_stage1":
            d_stars, lambda_dirs = [None] * len(configs), [0.0] * len(configs)
        elif recipe == "clap_paper_random_dir":
            d_stars = [random_directions(c.settings.k_dirs, model.d_model, c.generator, inputs.future.device)
                       for c in configs]
            lambda_dirs = [c.settings.lambda_dir for c in configs]
        else:
            # stage 2 compares against this same h(P_A), so it is handed on rather than computed again
            h_refs = readouts_without_p_b(model, inputs, p_as, configs)
            d_stars = [directions(h, inputs.challenging, c.settings.k_dirs) for h, c in zip(h_refs, configs)]
            lambda_dirs = [c.settings.lambda_dir for c in configs]
        reads = _mixture_reads(model, inputs, parts, configs, p_as)
        if shared.stage2_p_a == "trained":
            if h_refs[0] is None:  # the ablations: h(P_A) for L_reg all the same
                h_refs = readouts_without_p_b(model, inputs, p_as, configs)
            # one prompt of m + n rows that starts as [P_A, fresh P_B]; the set keeps stage 1's P_A beside it
            inits = [torch.nn.Parameter(torch.cat([p_a.detach(), parts.init(shared.n, model, inputs, c, "p_b").detach()],
                                                  dim=1)) for p_a, c in zip(p_as, configs)]
            stage2 = [Stage2Config(c, init, None, d, lam, c.settings.lambda_reg, h, mask, f)
                      for c, init, d, lam, h, mask, f in zip(configs, inits, d_stars, lambda_dirs, h_refs, masks,
                                                             reads.features)]
        else:
            stage2 = [Stage2Config(c, parts.init(shared.n, model, inputs, c, "p_b"), p_a, d, lam, c.settings.lambda_reg,
                                   h, mask, f)
                      for c, p_a, d, lam, h, mask, f in zip(configs, p_as, d_stars, lambda_dirs, h_refs, masks,
                                                            reads.features)]
    trained, logs, mixtures = train_stage2(model, inputs, stage2, parts.stage2_step)
    if recipe == "soft_prompt" or shared.stage2_p_a == "trained":
        prompts = [(p,) for p in trained]
    else:
        prompts = list(zip(p_as, trained))
    for config_losses, log, mask in zip(losses, logs, masks):
        if recipe == "soft_prompt":
            config_losses["plan"] = log.plan
        else:
            config_losses.update(plan=log.plan, direction=log.direction, reg=log.reg, total=log.total)
        if mask is not None:
            config_losses["stage2_frames"] = [float(mask.sum())]
    if model.weights_hash() != before:
        raise RuntimeError("the frozen planner's weights changed during prompt training")
    share = (time.perf_counter() - t0) / len(configs)
    kept_p_as = stage1_p_as if shared.stage2_p_a == "trained" else [None] * len(configs)
    return [PromptSet(recipe, p, d, config_losses, share, gate, reads.mixture(t, c), p_a)
            for c, (p, d, config_losses, gate, t, p_a) in enumerate(zip(prompts, d_stars, losses, gates, mixtures,
                                                                         kept_p_as))]


@dataclass(frozen=True)
class _MixtureReads:
    """Per configuration, what its frame-conditioned prompt reads, and the (N, d_f) training-frame features read
    that way (all None for constant prompts)."""

    reads: list[MixtureRead | None]
    features: list[torch.Tensor | None]

    def mixture(self, trained, c: int) -> PromptMixture | None:
        read = self.reads[c]
        if trained is None or read is None:
            return None
        return PromptMixture(trained.weight, trained.basis, trained.mean, trained.std, read.layer, read.feature,
                             read.prompt, read.n_reserved)


def _mixture_reads(model: Backbone, inputs: RoadblockInputs, parts: TrainingParts, configs: list[Config],
                   p_as: list[torch.Tensor | None]) -> _MixtureReads:
    if configs[0].settings.mixture is None:
        return _MixtureReads([None] * len(configs), [None] * len(configs))
    reads = [parts.mixture_read(model, inputs, c, p_a) for c, p_a in zip(configs, p_as)]
    # the very reader the stored mixture uses at deployment, on the cached training frames
    features = [read_feature(model, inputs.emb, inputs.cache, r.feature, r.layer, r.prompt, r.n_reserved)
                for r in reads]
    return _MixtureReads(reads, features)
