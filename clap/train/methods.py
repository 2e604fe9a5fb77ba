"""The methods that train prompts for one roadblock: CLAP as the paper specifies it, its ablations, and the
unconstrained soft prompt, all on the same frames with the same budget."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import torch

from clap.planner.reference import ReferencePlanner
from clap.train.gate import Gate, fit_gate
from clap.train.mixture import PromptMixture
from clap.train.settings import ClapSettings
from clap.train.stages import (RoadblockInputs, check_batchable, directions, frame_feature, init_prompt,
                               random_directions, readouts_without_b, stage1_batched, stage1_features, stage2_batched)

METHODS = ("clap_paper", "clap_paper_no_stage1", "clap_paper_random_dir", "soft_prompt")


@dataclass(frozen=True)
class PromptPair:
    method: str
    # spliced in order: (P_A, P_B), or (P,) for the soft prompt and for CLAP with P_A trained on in stage 2 (its
    # first m rows began as stage 1's P_A, which the gate keeps)
    prompts: tuple[torch.Tensor, ...]
    d_star: torch.Tensor | None  # (k, d)
    losses: dict[str, list[float]] = field(default_factory=dict)
    seconds: float = 0.0
    gate: Gate | None = None  # the per-frame application rule, when the settings ask for one
    mixture: PromptMixture | None = None  # conditions the last prompt on the frame, when the settings ask for one
    # stage 1's P_A (1, m, d) when stage 2 trained P_A on, so the prompts no longer hold it: h(P_A) as stage 1 saw it
    # stays inspectable (the report's embedding figure) whether or not a gate or mixture also keeps a copy
    stage1_p_a: torch.Tensor | None = None


def train_method(model: ReferencePlanner, inputs: RoadblockInputs, settings: ClapSettings, method: str) -> PromptPair:
    return train_method_batched(model, inputs, [settings], method)[0]


def train_method_batched(model: ReferencePlanner, inputs: RoadblockInputs, settings_list: list[ClapSettings],
                         method: str) -> list[PromptPair]:
    """``train_method`` for several configurations at once (e.g. seeds), one batched forward per step.

    The configurations must share ``stages.SHARED_FIELDS`` (shapes, epochs, batch size, readout layer); each
    result equals its own ``train_method`` run within float rounding (tests/test_batched_training.py). Each
    pair's ``seconds`` is its share of the batched wall time.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    check_batchable(settings_list)
    if settings_list[0].prompt_mixture and not 0 <= settings_list[0].mixture_block < model.n_layers:
        raise ValueError(f"mixture_layer {settings_list[0].mixture_block} outside the planner's blocks "
                         f"0..{model.n_layers - 1}")
    if method == "soft_prompt" and any(s.stage2_p_a != "frozen" for s in settings_list):
        raise ValueError("stage2_p_a applies to CLAP's recipes; the soft prompt has no P_A")
    before = model.weights_hash()
    gens = [torch.Generator().manual_seed(s.seed) for s in settings_list]
    t0 = time.perf_counter()
    n_configs = len(settings_list)
    losses: list[dict[str, list[float]]] = [{} for _ in settings_list]
    # A gate that also picks stage 2's frames is fitted before stage 2 (it needs only P_A). Otherwise it is fitted
    # after stage 2 as before, so configurations that do not ask for it keep their generator order and results.
    early = [s.apply_rule == "gate" and s.stage2_frames != "all" for s in settings_list]
    gates: list[Gate | None] = [None] * n_configs
    masks: list[torch.Tensor | None] = [None] * n_configs
    stage1_p_as: list[torch.Tensor | None] = [None] * n_configs  # the P_A a stage-1 gate reads (None: its own)
    if method == "soft_prompt":
        for c, s in enumerate(settings_list):
            if early[c]:
                gates[c], masks[c] = _gate_and_mask(model, inputs, s, None, gens[c])
        # one prompt of m + n rows on L_plan only, for the stage-2 budget plus stage 1's epochs
        budgets = [dataclasses.replace(s, stage2_epochs=s.stage1_epochs + s.stage2_epochs) for s in settings_list]
        rows = settings_list[0].m + settings_list[0].n
        # a stage-1 mixture feature reads the P_A of the gate fitted before stage 2 (the soft prompt has none else)
        reads = _mixture_reads(model, inputs, settings_list, [g.prompt if g is not None else None for g in gates])
        ps, logs, trained = stage2_batched(model, inputs, None, [None] * n_configs, budgets, gens, [0.0] * n_configs,
                                           [0.0] * n_configs, rows=rows, train_masks=masks,
                                           mixture_features=reads.features)
        prompts, d_stars = [(p,) for p in ps], [None] * n_configs
        for config_losses, log in zip(losses, logs):
            config_losses["plan"] = log.plan
    else:
        h_refs = None
        if method == "clap_paper_no_stage1":
            p_as = [init_prompt(s.m, model, inputs, s, g).detach() for s, g in zip(settings_list, gens)]
        else:
            p_as, supcon = stage1_batched(model, inputs, settings_list, gens)
            for config_losses, log in zip(losses, supcon):
                config_losses["supcon"] = log  # stage 1's loss: SupCon, plus the stage1_keep term when set
        stage1_p_as = list(p_as)
        for c, s in enumerate(settings_list):
            if early[c]:
                gates[c], masks[c] = _gate_and_mask(model, inputs, s, p_as[c], gens[c])
        if method == "clap_paper_no_stage1":
            d_stars, lambda_dirs = [None] * n_configs, [0.0] * n_configs
        elif method == "clap_paper_random_dir":
            d_stars = [random_directions(s.k_dirs, model.d_model, g) for s, g in zip(settings_list, gens)]
            lambda_dirs = [s.lambda_dir for s in settings_list]
        else:
            # stage 2 compares against this same h(P_A), so it is handed on rather than computed again
            h_refs = readouts_without_b(model, inputs, p_as, settings_list[0])
            d_stars = [directions(h, inputs.challenging, s.k_dirs) for h, s in zip(h_refs, settings_list)]
            lambda_dirs = [s.lambda_dir for s in settings_list]
        reads = _mixture_reads(model, inputs, settings_list, p_as)
        if settings_list[0].stage2_p_a == "trained":  # shared by the batch (stages.SHARED_FIELDS)
            if h_refs is None:  # the ablations: h(P_A) for L_reg all the same
                h_refs = readouts_without_b(model, inputs, p_as, settings_list[0])
            # one prompt of m + n rows that starts as [P_A, fresh P_B]; the pair keeps stage 1's P_A beside it
            ps, logs, trained = stage2_batched(model, inputs, None, d_stars, settings_list, gens, lambda_dirs,
                                               [s.lambda_reg for s in settings_list], h_refs=h_refs,
                                               train_masks=masks, leads=p_as, mixture_features=reads.features)
            prompts = [(p,) for p in ps]
        else:
            p_bs, logs, trained = stage2_batched(model, inputs, p_as, d_stars, settings_list, gens, lambda_dirs,
                                                 [s.lambda_reg for s in settings_list], h_refs=h_refs,
                                                 train_masks=masks, mixture_features=reads.features)
            prompts = list(zip(p_as, p_bs))
        for config_losses, log in zip(losses, logs):
            config_losses.update(plan=log.plan, direction=log.direction, reg=log.reg, total=log.total)
    for config_losses, mask in zip(losses, masks):
        if mask is not None:
            config_losses["stage2_frames"] = [float(mask.sum())]
    if model.weights_hash() != before:
        raise RuntimeError("the frozen planner's weights changed during prompt training")
    mixtures = reads.mixtures(trained)
    share = (time.perf_counter() - t0) / n_configs
    kept_p_as = stage1_p_as if settings_list[0].stage2_p_a == "trained" else [None] * n_configs
    pairs = [PromptPair(method, p, d, config_losses, share, gate, mixture, p_a)
             for p, d, config_losses, gate, mixture, p_a in zip(prompts, d_stars, losses, gates, mixtures, kept_p_as)]
    late = [s.apply_rule == "gate" and not e for s, e in zip(settings_list, early)]
    if any(late):
        pairs = [dataclasses.replace(pair, gate=train_gate(model, inputs, s, p_a, g)) if fit else pair
                 for pair, s, g, fit, p_a in zip(pairs, settings_list, gens, late, stage1_p_as)]
        share = (time.perf_counter() - t0) / n_configs
        pairs = [dataclasses.replace(pair, seconds=share) for pair in pairs]
    return pairs


@dataclass(frozen=True)
class _MixtureReads:
    """What each configuration's prompt mixture reads, once for training and as stored for deployment: per
    configuration (feature, the P_A a stage-1 feature is read with, P_B rows reserved behind it), and the (N, d_f)
    training-frame features read that way (None: constant prompts)."""

    reads: list[tuple[str, torch.Tensor | None, int]]
    features: list[torch.Tensor] | None
    layer: int

    def mixtures(self, trained: list) -> list[PromptMixture | None]:
        return [None if t is None else PromptMixture(t.weight, t.basis, t.mean, t.std, self.layer, feature, p_a, n)
                for t, (feature, p_a, n) in zip(trained, self.reads)]


def _mixture_reads(model: ReferencePlanner, inputs: RoadblockInputs, settings_list: list[ClapSettings],
                   p_as: list[torch.Tensor | None]) -> _MixtureReads:
    """Each configuration's mixture feature: read from the frame's rows alone (stages.FRAME_FEATURES: the visual
    rows' mean, the cameras' mean input rows, the frozen readout), or h(P_A) as stage 1 reads it with ``p_as``."""
    layer = settings_list[0].mixture_block  # shared by the batch (stages.SHARED_FIELDS)
    reads: list[tuple[str, torch.Tensor | None, int]] = []
    for s, p_a in zip(settings_list, p_as):
        if s.mixture_feature != "stage1":  # the frame's own rows, with no prompt
            reads.append((s.mixture_feature, None, 0))
        elif p_a is None:
            raise ValueError("mixture_feature='stage1' for the soft prompt reads the P_A of its gate: it needs "
                             "apply_rule='gate' with gate_feature='stage1' and a gate's stage2_frames")
        else:
            reads.append((f"stage1_{s.stage1_readout}", p_a, s.n))
    if not settings_list[0].prompt_mixture:
        return _MixtureReads(reads, None, layer)
    # the very reader the stored mixture uses at deployment (the gate's too), on the cached training frames
    features = [frame_feature(model, inputs.emb, inputs.cache, feature, layer, p_a, n) for feature, p_a, n in reads]
    return _MixtureReads(reads, features, layer)


def _gate_and_mask(model: ReferencePlanner, inputs: RoadblockInputs, settings: ClapSettings,
                   p_a: torch.Tensor | None, gen: torch.Generator) -> tuple[Gate, torch.Tensor]:
    """The roadblock's gate, fitted before stage 2, and the training frames it accepts (stage 2's frames).

    A gate that accepts no challenging training frame would leave L_plan and L_dir nothing to train P_B on, and P_B
    would reach deployment untrained; stage 2 then falls back to every frame (the count in the losses says so)."""
    features, gate = _fit_gate(model, inputs, settings, p_a, gen)
    bar = gate.threshold if settings.stage2_threshold is None else settings.stage2_threshold
    mask = gate.probability(features) > bar
    if settings.stage2_frames == "gate_accepted_hard":
        mask = mask | ~inputs.challenging
    if not (mask & inputs.challenging).any():
        mask = torch.ones_like(mask)
    return gate, mask


def train_gate(model: ReferencePlanner, inputs: RoadblockInputs, settings: ClapSettings, p_a: torch.Tensor | None,
               gen: torch.Generator) -> Gate:
    """The roadblock's per-frame rule from its training frames. A stage-1 feature reads h(P_A): CLAP's own P_A,
    or for a method without one (``p_a=None``: the soft prompt given the same rule) a P_A trained by stage 1 for
    the gate only."""
    return _fit_gate(model, inputs, settings, p_a, gen)[1]


def _fit_gate(model: ReferencePlanner, inputs: RoadblockInputs, settings: ClapSettings, p_a: torch.Tensor | None,
              gen: torch.Generator) -> tuple[torch.Tensor, Gate]:
    """``train_gate`` and the (N, d) training-frame features it was fitted on."""
    if settings.gate_feature == "visual":
        features = inputs.cache.visual[settings.layer]
        return features, fit_gate(features, inputs.challenging, "visual", l2=settings.gate_l2, layer=settings.layer,
                                  threshold=settings.gate_threshold)
    if p_a is None:
        p_a = stage1_batched(model, inputs, [settings], [gen])[0][0]
    features = stage1_features(model, inputs, p_a, settings)
    return features, fit_gate(features, inputs.challenging, f"stage1_{settings.stage1_readout}", l2=settings.gate_l2,
                              layer=settings.layer, prompt=p_a, n_reserved=settings.n,
                              threshold=settings.gate_threshold)
