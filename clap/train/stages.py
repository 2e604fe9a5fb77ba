"""CLAP's two stages for one roadblock, on a frozen backbone with a prefix cache.

Readout (docs/method.md): h = mean over the suffix rows (every row after P_B)
of the output of block ``settings.layer``. "h(P_A) without P_B" is the forward
with P_B left out and every position id kept, which equals masking P_B's
columns (tests/test_planner.py); P_A is frozen in stage 2, so h(P_A) is computed
once before it. The frames' visual rows never depend on the prompts, so their
keys and values are cached once per roadblock and reused by every step; in
stage 2 the frozen P_A's rows are cached with them, so a step computes only P_B
and the suffix (equal to the full forward within float rounding,
tests/test_batched_training.py).

Several prompt configurations (seeds, lambdas, init scale, lr) train in one
batched forward: each step concatenates every configuration's own mini-batch,
each configuration's prompt expanded over its own rows, and sums the
per-configuration losses. A row of the batch never sees another row (attention
runs within a sequence), so each loss depends on its own configuration's prompt
only: its gradient, and Adam's elementwise update, are those of the separate run.
Each configuration keeps its own generator, drawn in the same order as a run on
its own, so its init and batch order are the same too. ``stage1`` and ``stage2``
are the one-configuration case of the batched code and take exactly its steps.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from clap.planner.backbone import Embedded
from clap.planner.reference import PrefixCache, ReferencePlanner
from clap.train.settings import ClapSettings
from clap.train.supcon import supcon_loss

# What every configuration of one batched run must agree on: the prompt shapes and positions, the readout, and the
# number and size of steps (anything else is applied per configuration to its own slice of the batch)
SHARED_FIELDS = ("m", "n", "stage1_epochs", "stage2_epochs", "batch_size", "layer", "stage1_readout", "deep_prompt",
                 "stage2_p_a", "prompt_mixture", "mixture_layer")


@dataclass(frozen=True)
class RoadblockInputs:
    """One roadblock's training frames, embedded and cached once."""

    emb: Embedded
    cache: PrefixCache
    future: torch.Tensor  # (N, 8, 3)
    challenging: torch.Tensor  # (N,) bool
    labels: torch.Tensor  # (N,) fine-label codes

    def __len__(self) -> int:
        return self.future.shape[0]

    def take(self, idx: torch.Tensor) -> tuple[Embedded, PrefixCache]:
        e = self.emb
        if hasattr(e, "select"):  # a backbone's own Embedded that carries more per frame (e.g. Qwen-VL's token ids)
            return e.select(idx), self.cache.select(idx)
        return Embedded(e.prefix[idx], e.suffix[idx], e.n_queries, e.base[idx]), self.cache.select(idx)


@torch.no_grad()
def prepare(model: ReferencePlanner, batch: dict[str, torch.Tensor], future: torch.Tensor, challenging: torch.Tensor,
            labels: torch.Tensor) -> RoadblockInputs:
    emb = model.embed(batch)
    return RoadblockInputs(emb, model.cache_prefix(emb), future, challenging.bool(), labels.long())


def check_batchable(settings_list: list[ClapSettings]) -> None:
    if not settings_list:
        raise ValueError("at least one configuration is needed")
    first = settings_list[0]
    for s in settings_list[1:]:
        differing = [f for f in SHARED_FIELDS if getattr(s, f) != getattr(first, f)]
        if differing:
            raise ValueError(f"configurations trained in one batch must share {differing}")


def init_prompt(rows: int, model: ReferencePlanner, inputs: RoadblockInputs, settings: ClapSettings,
                gen: torch.Generator, deep: bool = False) -> torch.nn.Parameter:
    """(1, rows, d), or with ``deep`` (1, n_layers, rows, d): rows of its own at the input of every block."""
    shape = (1, model.n_layers, rows, model.d_model) if deep else (1, rows, model.d_model)
    x = torch.randn(*shape, generator=gen)
    if settings.init == "token_norm":  # rows as long as the planner's own input rows
        x = x / x.norm(dim=-1, keepdim=True) * inputs.emb.suffix.norm(dim=-1).mean()
    return torch.nn.Parameter(x * settings.init_scale)


def _adam(params: list[torch.nn.Parameter | list[torch.nn.Parameter]],
          settings_list: list[ClapSettings]) -> torch.optim.Adam:
    # one group per configuration (its prompt, or its prompt and mixture), so each keeps its own lr; Adam's update is
    # elementwise, so grouping changes nothing
    return torch.optim.Adam([{"params": p if isinstance(p, list) else [p], "lr": s.lr}
                             for p, s in zip(params, settings_list)])


def _joint_batches(n: int, size: int, gens: list[torch.Generator]):
    """Per step, each configuration's mini-batch indices: one permutation per epoch from its own generator, drawn
    when the epoch starts as in a run on its own."""
    orders = [torch.randperm(n, generator=g) for g in gens]
    for start in range(0, n, size):
        yield [order[start:start + size] for order in orders]


def _stacked(idx_per_config: list[torch.Tensor]) -> torch.Tensor:
    return idx_per_config[0] if len(idx_per_config) == 1 else torch.cat(idx_per_config)


def _per_row(prompts: list[torch.Tensor], rows_per_config: int) -> torch.Tensor:
    """Each configuration's (1, r, d) prompt over its own rows of the stacked batch; one stays (1, r, d) and is
    broadcast by the planner, exactly the single-configuration graph."""
    if len(prompts) == 1:
        return prompts[0]
    return torch.cat([p.expand(rows_per_config, *p.shape[1:]) for p in prompts])


def _sum(losses: list[torch.Tensor]) -> torch.Tensor:
    # not sum(): no leading 0 + loss, so one configuration's graph is exactly the single run's
    total = losses[0]
    for loss in losses[1:]:
        total = total + loss
    return total


def _readout(model, inputs, idx, prompts, settings, dropped=(), use_cache=True, readout_only=False):
    emb, cache = inputs.take(idx)
    return model.run(emb, prompts, layer=settings.layer, dropped_prompts=dropped, cache=cache if use_cache else None,
                     readout_only=readout_only)


def stage1_step_losses(model: ReferencePlanner, inputs: RoadblockInputs, p_as: list[torch.Tensor],
                       settings_list: list[ClapSettings], idx_per_config: list[torch.Tensor],
                       use_cache: bool = True, frozen_traj: torch.Tensor | None = None) -> list[torch.Tensor]:
    """Each configuration's SupCon loss on its own mini-batch, from one forward over all of them (P_B's rows
    reserved but left out), plus ``stage1_keep`` times the ADE between the trajectory with P_A alone and the
    frozen planner's ``frozen_traj`` (N, 8, 3). ``use_cache=False`` runs the full sequence (tests compare the two)."""
    shared = settings_list[0]
    rows = len(idx_per_config[0])
    slot_b = torch.zeros(1, shared.n, model.d_model)
    keep = any(s.stage1_keep > 0 for s in settings_list)
    if keep and frozen_traj is None:
        raise ValueError("stage1_keep needs the frozen planner's trajectories")
    out = _readout(model, inputs, _stacked(idx_per_config), [_per_row(p_as, rows), slot_b], shared, dropped=(1,),
                   use_cache=use_cache, readout_only=not keep)
    h = out.prompt_readout if shared.stage1_readout == "prompt_rows" else out.readout
    # SupCon contrasts frames within one configuration's batch only, never across configurations
    losses = [supcon_loss(h_c, inputs.challenging[idx], inputs.labels[idx], s.tau, s.supcon_lambda)
              for h_c, idx, s in zip(h.split(rows), idx_per_config, settings_list)]
    if keep:
        losses = [loss + s.stage1_keep * _ade(traj, frozen_traj[idx]).mean() if s.stage1_keep > 0 else loss
                  for loss, traj, idx, s in zip(losses, out.trajectory.split(rows), idx_per_config, settings_list)]
    return losses


def stage1_batched(model: ReferencePlanner, inputs: RoadblockInputs, settings_list: list[ClapSettings],
                   gens: list[torch.Generator]) -> tuple[list[torch.Tensor], list[list[float]]]:
    """``stage1`` for several configurations in one batched forward per step: their P_As and epoch losses."""
    check_batchable(settings_list)
    shared = settings_list[0]
    p_as = [init_prompt(shared.m, model, inputs, s, g) for s, g in zip(settings_list, gens)]
    frozen_traj = None
    if any(s.stage1_keep > 0 for s in settings_list):
        frozen_traj = _frozen_outputs(model, inputs, shared).trajectory
    opt = _adam(p_as, settings_list)
    losses: list[list[float]] = [[] for _ in settings_list]
    for _ in range(shared.stage1_epochs):
        totals, count = [0.0] * len(settings_list), 0
        for idx_per_config in _joint_batches(len(inputs), shared.batch_size, gens):
            rows = len(idx_per_config[0])
            per_config = stage1_step_losses(model, inputs, p_as, settings_list, idx_per_config,
                                            frozen_traj=frozen_traj)
            opt.zero_grad(set_to_none=True)
            _sum(per_config).backward()
            opt.step()
            totals = [t + loss.item() * rows for t, loss in zip(totals, per_config)]
            count += rows
        for log, t in zip(losses, totals):
            log.append(t / count)
    return [p.detach() for p in p_as], losses


def stage1(model: ReferencePlanner, inputs: RoadblockInputs, settings: ClapSettings,
           gen: torch.Generator) -> tuple[torch.Tensor, list[float]]:
    """Train P_A with SupCon on h(P_A) (P_B's rows reserved but left out)."""
    (p_a,), (losses,) = stage1_batched(model, inputs, [settings], [gen])
    return p_a, losses


@torch.no_grad()
def readouts_without_b(model: ReferencePlanner, inputs: RoadblockInputs, p_as: list[torch.Tensor],
                       settings: ClapSettings) -> list[torch.Tensor]:
    """``readout_without_b`` for several P_As (one per configuration) in one forward."""
    n = len(inputs)
    idx = torch.arange(n)
    slot_b = torch.zeros(1, settings.n, model.d_model)
    h = _readout(model, inputs, idx if len(p_as) == 1 else idx.repeat(len(p_as)), [_per_row(p_as, n), slot_b],
                 settings, dropped=(1,), readout_only=True).readout
    return list(h.split(n))


@torch.no_grad()
def stage1_view(model: ReferencePlanner, emb: Embedded, p_a: torch.Tensor, n_reserved: int, layer: int,
                readout: str = "suffix", cache: PrefixCache | None = None) -> torch.Tensor:
    """(B, d) h(P_A) as stage 1 reads it: P_B's ``n_reserved`` rows left out with every position kept, read from
    the suffix rows or (``readout="prompt_rows"``) from P_A's own rows. Training, the gate and the report share it."""
    slot = torch.zeros(1, n_reserved, p_a.shape[-1])
    out = model.run(emb, [p_a, slot], layer=layer, dropped_prompts=(1,), cache=cache, readout_only=True)
    return out.prompt_readout if readout == "prompt_rows" else out.readout


# the frame features read from the frame's own rows alone, with no prompt (the others read h(P_A))
FRAME_FEATURES = ("visual", "readout", "visual_readout", "cameras", "camera_columns")


@torch.no_grad()
def frame_feature(model: ReferencePlanner, emb: Embedded, cache: PrefixCache | None, feature: str, layer: int,
                  prompt: torch.Tensor | None = None, n_reserved: int = 0) -> torch.Tensor:
    """(B, d_f) a per-frame rule's input from the frame's own inputs: the mean of its visual rows at block ``layer``
    (``feature="visual"``), the frozen planner's readout there with no prompt (``"readout"``), both concatenated
    (``"visual_readout"``), the visual mean followed by each camera's mean input row (``"cameras"``) and also the
    front camera's in four column groups (``"camera_columns"``, Backbone.camera_means), or h(P_A) as stage 1 reads
    it with the stored ``prompt`` (``"stage1_suffix"`` or ``"stage1_prompt_rows"``). The gate and the prompt
    mixture share it."""
    if feature in FRAME_FEATURES:
        cache = cache if cache is not None else model.cache_prefix(emb)
        parts = []
        if feature != "readout":
            parts.append(cache.visual[layer])
        if feature in ("readout", "visual_readout"):
            parts.append(model.run(emb, [], layer=layer, cache=cache, readout_only=True).readout)
        if feature in ("cameras", "camera_columns"):
            parts.append(model.camera_means(emb, 4 if feature == "camera_columns" else 0).flatten(1))
        return torch.cat(parts, dim=1)
    if not feature.startswith("stage1_"):
        raise ValueError(f"unknown frame feature {feature!r}")
    return stage1_view(model, emb, prompt, n_reserved, layer, feature.removeprefix("stage1_"), cache)


@torch.no_grad()
def stage1_features(model: ReferencePlanner, inputs: RoadblockInputs, p_a: torch.Tensor,
                    settings: ClapSettings) -> torch.Tensor:
    """(N, d) what stage 1 read for every training frame."""
    return stage1_view(model, inputs.emb, p_a, settings.n, settings.layer, settings.stage1_readout, inputs.cache)


@torch.no_grad()
def readout_without_b(model: ReferencePlanner, inputs: RoadblockInputs, p_a: torch.Tensor | None,
                      settings: ClapSettings) -> torch.Tensor:
    """(N, d) h(P_A) with P_B left out (positions kept); with no P_A, the frozen readout."""
    if p_a is None:  # the frozen planner exactly as evaluated: no prompt rows at all
        return _frozen_outputs(model, inputs, settings).readout
    return readouts_without_b(model, inputs, [p_a], settings)[0]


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


def random_directions(k: int, dim: int, gen: torch.Generator) -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.randn(dim, k, generator=gen))
    return q.T.contiguous()


def _ade(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    return torch.linalg.norm(pred[..., :2] - gt[..., :2], dim=-1).mean(dim=-1)


@dataclass(frozen=True)
class Stage2Losses:
    total: list[float]
    plan: list[float]
    direction: list[float]
    reg: list[float]


def _term_frames(inputs: RoadblockInputs, idx: torch.Tensor, train_mask: torch.Tensor | None,
                 settings: ClapSettings) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The frames of mini-batch ``idx`` each stage-2 term averages over: L_plan's, the hard ones (L_dir) and the
    normal ones (L_reg), all within ``train_mask`` (None: every frame)."""
    ch = inputs.challenging[idx]
    keep = torch.ones_like(ch) if train_mask is None else train_mask[idx]
    hard, normal = ch & keep, ~ch & keep
    return (keep if settings.plan_frames == "all" else hard), hard, normal


def _stage2_loss(trajectory: torch.Tensor, h: torch.Tensor, h0: torch.Tensor, idx: torch.Tensor,
                 inputs: RoadblockInputs, d_star: torch.Tensor | None, settings: ClapSettings, lambda_dir: float,
                 lambda_reg: float, frozen_traj: torch.Tensor | None,
                 train_mask: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
    """One configuration's (total, L_plan, L_dir, L_reg) on its own mini-batch ``idx``: every mean runs over that
    configuration's frames only, and with a ``train_mask`` (N,) over the frames it marks."""
    planned, hard, normal = _term_frames(inputs, idx, train_mask, settings)
    ade = _ade(trajectory, inputs.future[idx])
    l_plan = ade[planned].mean() if planned.any() else ade.sum() * 0
    if settings.normalise_h:
        h, h0 = F.normalize(h, dim=-1), F.normalize(h0, dim=-1)
    dh = h - h0
    if d_star is not None and hard.any():
        projection = (dh[hard] @ d_star.T).sum(dim=1)
        l_dir = (-projection if settings.dir_margin is None else F.relu(settings.dir_margin - projection)).mean()
    else:
        l_dir = dh.sum() * 0
    l_reg = dh[normal].square().sum(dim=1).mean() if normal.any() else dh.sum() * 0
    loss = l_plan + lambda_dir * l_dir + lambda_reg * l_reg
    if frozen_traj is not None and settings.extra_loss == "normal_consistency" and normal.any():
        loss = loss + settings.extra_weight * _ade(trajectory[normal], frozen_traj[idx][normal]).mean()
    return loss, l_plan, l_dir, l_reg


@dataclass(frozen=True)
class Stage2Fixed:
    """Everything stage 2 holds fixed for each configuration, computed once before its first step."""

    h_refs: list[torch.Tensor]  # (N, d) h(P_A) without P_B, or the frozen readout for a lone prompt
    d_stars: list[torch.Tensor | None]
    lambda_dirs: list[float]
    lambda_regs: list[float]
    frozen_traj: torch.Tensor | None  # (N, 8, 3) the frozen planner's trajectories (normal-consistency loss)
    # P_A is frozen in stage 2 and comes before P_B, so under causal attention its rows' keys and values never
    # change either: cached with the prefix, a step computes only P_B and the suffix. Row c * N + i holds
    # configuration c's frame i. None: only the visual prefix is cached (P_A's rows recomputed every step).
    through_p_a: PrefixCache | None = None
    # per configuration, the (N,) frames its losses average over (None: all), e.g. those its gate accepts
    train_masks: list[torch.Tensor | None] | None = None
    # per configuration, (N, d_f) the frames' standardised features its prompt mixture reads (None: constant prompts)
    mixture_z: list[torch.Tensor] | None = None


def _cache_through_p_a(model: ReferencePlanner, inputs: RoadblockInputs, p_as: list[torch.Tensor]) -> PrefixCache:
    """The prefix followed by each configuration's P_A, cached as one longer prefix (its ``visual`` then also
    averages P_A's rows; stage 2 never reads it). Only for the reference planner, whose position ids are the row
    indices, so P_A's rows keep theirs as prefix rows; a backbone that derives positions from token ids (Qwen-VL's
    M-RoPE) caches its own prefix only."""
    n, e, n_configs = len(inputs), inputs.emb, len(p_as)
    rows = torch.cat([e.prefix.repeat(n_configs, 1, 1), torch.cat([p.expand(n, -1, -1) for p in p_as])], dim=1)
    with torch.no_grad():
        return model.cache_prefix(Embedded(rows, e.suffix.repeat(n_configs, 1, 1), e.n_queries,
                                           e.base.repeat(n_configs, 1, 1)))


def mixed_prompt(base: torch.Tensor, weight: torch.Tensor, basis: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """(B, r, d) ``base`` (1, r, d) plus, per frame of the standardised features ``z`` (B, d_f), the basis prompts
    (K, r, d) weighted by ``z @ weight`` (B, K): a frame-conditioned prompt (clap/train/mixture.py). Training and
    prediction share it."""
    return base + torch.einsum("bk,krd->brd", z @ weight, basis)


def feature_stats(features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std (floored) of the training frames' features, the standardisation a mixture keeps."""
    x = features.detach().float()
    return x.mean(dim=0), x.std(dim=0).clamp_min(1e-6)


@dataclass(frozen=True)
class TrainedMixture:
    """One configuration's trained mixture weights and basis prompts, and the standardisation of what they read."""

    weight: torch.Tensor  # (d_f, K)
    basis: torch.Tensor  # (K, r, d)
    mean: torch.Tensor  # (d_f,)
    std: torch.Tensor  # (d_f,)


def _trained_rows(p_bs: list[torch.Tensor], mixtures: list[tuple[torch.Tensor, torch.Tensor]] | None,
                  z: list[torch.Tensor] | None, idx_per_config: list[torch.Tensor]) -> torch.Tensor:
    """The trained prompt's rows over the stacked batch: each configuration's constant prompt, or with
    ``mixtures`` ((weight, basis) per configuration) its prompt plus each frame's mixture of its basis prompts."""
    if mixtures is None:
        return _per_row(p_bs, len(idx_per_config[0]))
    return torch.cat([mixed_prompt(p, w, basis, z_c[i])
                      for p, (w, basis), z_c, i in zip(p_bs, mixtures, z, idx_per_config)])


def stage2_step_losses(model: ReferencePlanner, inputs: RoadblockInputs, p_as: list[torch.Tensor] | None,
                       p_bs: list[torch.Tensor], settings_list: list[ClapSettings], idx_per_config: list[torch.Tensor],
                       fixed: Stage2Fixed, use_cache: bool = True,
                       mixtures: list[tuple[torch.Tensor, torch.Tensor]] | None = None
                       ) -> list[tuple[torch.Tensor, ...]]:
    """Each configuration's (total, L_plan, L_dir, L_reg) on its own mini-batch, from one forward over all of
    them; with ``mixtures`` (per configuration its mixture weight and basis prompts, reading ``fixed.mixture_z``)
    the trained prompt is conditioned on each frame. ``use_cache=False`` runs the full sequence (tests compare the
    two)."""
    b = len(idx_per_config[0])
    idx = _stacked(idx_per_config)
    trained = _trained_rows(p_bs, mixtures, fixed.mixture_z, idx_per_config)
    if use_cache and p_as is not None and fixed.through_p_a is not None:
        n = len(inputs)
        cached_rows = _stacked([c * n + i for c, i in enumerate(idx_per_config)])
        emb, _ = inputs.take(idx)
        out = model.run(emb, [trained], layer=settings_list[0].layer, cache=fixed.through_p_a.select(cached_rows))
    else:
        prompts = [trained] if p_as is None else [_per_row(p_as, b), trained]
        out = _readout(model, inputs, idx, prompts, settings_list[0], use_cache=use_cache)
    masks = fixed.train_masks or [None] * len(settings_list)
    return [
        _stage2_loss(traj, h, h_ref[i], i, inputs, d_star, s, lam_dir, lam_reg, fixed.frozen_traj, mask)
        for traj, h, h_ref, i, d_star, s, lam_dir, lam_reg, mask in zip(
            out.trajectory.split(b), out.readout.split(b), fixed.h_refs, idx_per_config, fixed.d_stars,
            settings_list, fixed.lambda_dirs, fixed.lambda_regs, masks)
    ]


@torch.no_grad()
def _frozen_outputs(model: ReferencePlanner, inputs: RoadblockInputs, settings: ClapSettings):
    return _readout(model, inputs, torch.arange(len(inputs)), [], settings)


def stage2_fixed(model: ReferencePlanner, inputs: RoadblockInputs, p_as: list[torch.Tensor] | None,
                 d_stars: list[torch.Tensor | None], settings_list: list[ClapSettings], lambda_dirs: list[float],
                 lambda_regs: list[float], h_refs: list[torch.Tensor] | None = None,
                 cache_p_a: bool = True, train_masks: list[torch.Tensor | None] | None = None) -> Stage2Fixed:
    """Each configuration's stage-2 references; ``h_refs`` when the caller has h(P_A) already; ``train_masks``:
    each configuration's frames its losses average over (None: all)."""
    frozen = None  # the planner with no prompts, shared by every configuration
    if (p_as is None and h_refs is None) or any(s.extra_loss == "normal_consistency" for s in settings_list):
        frozen = _frozen_outputs(model, inputs, settings_list[0])
    if h_refs is None:
        h_refs = ([frozen.readout] * len(settings_list) if p_as is None
                  else readouts_without_b(model, inputs, p_as, settings_list[0]))
    cacheable = cache_p_a and p_as is not None and isinstance(model, ReferencePlanner)
    through_p_a = _cache_through_p_a(model, inputs, p_as) if cacheable else None
    return Stage2Fixed(h_refs, d_stars, lambda_dirs, lambda_regs, None if frozen is None else frozen.trajectory,
                       through_p_a, train_masks)


def stage2_batched(model: ReferencePlanner, inputs: RoadblockInputs, p_as: list[torch.Tensor] | None,
                   d_stars: list[torch.Tensor | None], settings_list: list[ClapSettings], gens: list[torch.Generator],
                   lambda_dirs: list[float], lambda_regs: list[float], rows: int | None = None,
                   h_refs: list[torch.Tensor] | None = None, train_masks: list[torch.Tensor | None] | None = None,
                   leads: list[torch.Tensor] | None = None, mixture_features: list[torch.Tensor] | None = None
                   ) -> tuple[list[torch.Tensor], list[Stage2Losses], list[TrainedMixture | None]]:
    """``stage2`` for several configurations in one batched forward per step. ``h_refs``: each configuration's
    h(P_A) without P_B if already computed (for the directions), so it is not computed twice; ``train_masks``:
    each configuration's (N,) frames its losses average over (None: all). Every configuration takes the same
    steps over the same epochs either way. ``leads`` (with ``p_as=None``): each configuration's (1, r, d) rows placed
    before its fresh ``rows`` and trained with them as one prompt (CLAP with P_A trained on in stage 2). With
    ``prompt_mixture`` K > 0 each configuration also trains K basis prompts and their per-frame weights, which
    read ``mixture_features`` (per configuration (N, d_f); None: the feature its settings name, read here),
    returned as its ``TrainedMixture`` (otherwise None)."""
    check_batchable(settings_list)
    shared = settings_list[0]
    p_bs = [init_prompt(rows or shared.n, model, inputs, s, g, deep=s.deep_prompt) for s, g in zip(settings_list, gens)]
    if leads is not None:
        if p_as is not None or shared.deep_prompt:
            raise ValueError("leads need p_as=None and input prompts")
        p_bs = [torch.nn.Parameter(torch.cat([lead.detach(), p.detach()], dim=1)) for lead, p in zip(leads, p_bs)]
    fixed = stage2_fixed(model, inputs, p_as, d_stars, settings_list, lambda_dirs, lambda_regs, h_refs,
                         train_masks=train_masks)
    mixtures, stats = None, []
    if shared.prompt_mixture:
        # features no prompt being trained can change, standardised on the training frames; the weights start at
        # zero, so each frame starts with the constant prompt
        if mixture_features is None:  # what each configuration's settings name, read from the frames alone
            if any(s.mixture_feature == "stage1" for s in settings_list):
                raise ValueError("a stage-1 mixture feature is h(P_A) read with stage 1's P_A: pass mixture_features")
            mixture_features = [frame_feature(model, inputs.emb, inputs.cache, s.mixture_feature, s.mixture_block)
                                for s in settings_list]
        stats = [feature_stats(f) for f in mixture_features]
        fixed = dataclasses.replace(fixed, mixture_z=[(f.float() - mean) / std
                                                      for f, (mean, std) in zip(mixture_features, stats)])
        mixtures = [(torch.nn.Parameter(torch.zeros(f.shape[1], shared.prompt_mixture)),
                     torch.nn.Parameter(torch.randn(shared.prompt_mixture, *p.shape[1:], generator=g) * s.init_scale))
                    for f, p, s, g in zip(mixture_features, p_bs, settings_list, gens)]
    opt = _adam(p_bs if mixtures is None else [[p, *mix] for p, mix in zip(p_bs, mixtures)], settings_list)
    logs = [Stage2Losses([], [], [], []) for _ in settings_list]
    masks = train_masks or [None] * len(settings_list)
    for _ in range(shared.stage2_epochs):
        # per configuration: weighted sums of (total, L_plan, L_dir, L_reg) and of their weights
        sums = [[0.0] * 4 for _ in settings_list]
        weights = [[0] * 4 for _ in settings_list]
        for idx_per_config in _joint_batches(len(inputs), shared.batch_size, gens):
            per_config = stage2_step_losses(model, inputs, p_as, p_bs, settings_list, idx_per_config, fixed,
                                            mixtures=mixtures)
            opt.zero_grad(set_to_none=True)
            objective = [terms[0] for terms in per_config]
            if mixtures is not None:
                objective = [t + s.mixture_l2 * w.pow(2).sum() if s.mixture_l2 else t
                             for t, (w, _), s in zip(objective, mixtures, settings_list)]
            _sum(objective).backward()
            opt.step()
            for config_sums, config_weights, terms, idx, mask, s in zip(sums, weights, per_config, idx_per_config,
                                                                         masks, settings_list):
                # each term is a mean over its own frames of the batch (hard or normal, within the train mask), so
                # the epoch's log weights it by their count: a batch with none of them does not dilute the curve.
                # The total stays the per-step objective, weighted by batch size
                counts = [len(idx), *(int(frames.sum()) for frames in _term_frames(inputs, idx, mask, s))]
                for j, (v, w) in enumerate(zip(terms, counts)):
                    config_sums[j] += v.item() * w
                    config_weights[j] += w
        for log, config_sums, config_weights in zip(logs, sums, weights):
            for lst, v, w in zip((log.total, log.plan, log.direction, log.reg), config_sums, config_weights):
                lst.append(v / w if w else 0.0)
    records: list[TrainedMixture | None] = [None] * len(settings_list)
    if mixtures is not None:
        records = [TrainedMixture(w.detach(), basis.detach(), mean, std)
                   for (w, basis), (mean, std) in zip(mixtures, stats)]
    return [p.detach() for p in p_bs], logs, records


def stage2(model: ReferencePlanner, inputs: RoadblockInputs, p_a: torch.Tensor | None, d_star: torch.Tensor | None,
           settings: ClapSettings, gen: torch.Generator, lambda_dir: float, lambda_reg: float,
           rows: int | None = None, h_ref: torch.Tensor | None = None) -> tuple[torch.Tensor, Stage2Losses]:
    """Train P_B (P_A frozen) on L_plan + lambda_dir L_dir + lambda_reg L_reg.

    With ``p_a=None`` the trained prompt stands alone in the slot (the soft-prompt
    baseline, ``rows`` rows); the regulariser then compares against the frozen planner.
    ``h_ref``: h(P_A) without P_B if the caller has it already.
    """
    if settings.prompt_mixture:
        raise ValueError("stage2 returns a constant prompt; a prompt mixture needs stage2_batched")
    (p_b,), (log,), _ = stage2_batched(model, inputs, None if p_a is None else [p_a], [d_star], [settings], [gen],
                                       [lambda_dir], [lambda_reg], rows, None if h_ref is None else [h_ref])
    return p_b, log
