"""The knobs the method research tried, on top of the product's training code.

The product (clap.train) ships only what a registered method sets. Rounds 1-23 (research/journal.md) also tried other
initialisations, stage-1 readouts and terms, gates read from other features or fitted after stage 2, other frames for
stage 2, deep prompts, and other features, blocks and penalties for the prompt mixture. ``ResearchSettings`` holds
them beside the product's settings (it is a ClapSettings, so the product code reads it unchanged), and
``research_parts`` gives the product's recipes the parts that honour them. With every research knob at its default
a variant trains exactly as the product does (tests/harnesses/test_research.py checks that).

Old commands name variants in the flat vocabulary the settings had then (``apply_rule="gate"``,
``gate_threshold``, ``prompt_mixture``, ...); ``from_flat`` reads it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

import torch

from clap.methods.settings import ClapSettings, GateSettings, MixtureSettings, SettingsError
from clap.planner.backbone import Backbone, Capability
from clap.prompting.features import FRONT_COLUMNS, read_feature, register_feature
from clap.prompting.gate import Gate
from clap.train.batching import (Config, RoadblockInputs, device_of, frozen_outputs, init_prompt, per_row, run_on,
                                 stacked)
from clap.train.adapter import train_adapter
from clap.train.gate import fit_gate
from clap.train.recipes import MixtureRead, TrainingParts, adapter_gate, train_methods
from clap.train.stage1 import supcon_step, train_stage1
from clap.train.stage2 import Stage2Config, Stage2State, Stage2Terms, stage2_forward, stage2_terms, term_frames
from clap.train.supcon import supcon_loss


@dataclass(frozen=True, slots=True)
class ResearchSettings(ClapSettings):
    init: Literal["normal", "token_norm"] = "normal"  # N(0, init_scale^2), or rows scaled to the suffix rows' norm
    # stage 1 adds this weight times the ADE between the trajectory with P_A alone and the frozen planner's
    stage1_keep: float = 0.0
    extra_loss: Literal["none", "normal_consistency"] = "none"  # stage 2 keeps the frozen output on normal frames
    extra_weight: float = 0.0
    # what SupCon (and the gate, and a stage-1 mixture feature) reads: the suffix rows, or P_A's own rows
    stage1_readout: Literal["suffix", "prompt_rows"] = "suffix"
    gate_feature: Literal["stage1", "visual"] = "stage1"  # h(P_A), or the frozen visual rows' mean
    # with a gate: stage 2 on the frames it accepts (the product), on the hard ones it accepts and every normal
    # frame, or on every frame with the gate fitted after stage 2
    stage2_frames: Literal["gate_accepted", "gate_accepted_hard", "all"] = "gate_accepted"
    stage2_threshold: float | None = None  # the p(challenging) a frame needs to enter stage 2 (None: the gate's)
    deep_prompt: bool = False  # P_B (the soft prompt's rows) at the input of every block
    # what the mixture reads in place of the product's ``mixture.feature`` (None: the product's)
    mixture_feature: Literal["camera_columns", "visual", "cameras", "readout", "visual_readout", "stage1",
                             "camera_columns_ego"] | None \
        = None
    mixture_layer: int | None = None  # the block the mixture's visual mean or readout is read at (None: layer)
    mixture_l2: float = 0.0  # L2 penalty on the mixture's weights
    # issue 28: what L_plan pulls toward: the expert's trajectory, or the trajectory of a teacher (every weight of a
    # copy of the planner fine-tuned on the same training frames for teacher_epochs), or their mean
    plan_target: Literal["expert", "teacher", "mean"] = "expert"
    teacher_epochs: int = 100

    def __post_init__(self) -> None:
        ClapSettings.__post_init__(self)
        if self.stage1_keep < 0 or self.extra_weight < 0 or self.mixture_l2 < 0:
            raise SettingsError("stage1_keep, extra_weight and mixture_l2 must be >= 0")
        if self.extra_loss == "none" and self.extra_weight:
            raise SettingsError("extra_weight needs an extra_loss")
        if self.stage2_threshold is not None:
            if self.gate is None or self.stage2_frames == "all":
                raise SettingsError("stage2_threshold needs a gate fitted before stage 2")
            if not 0 < self.stage2_threshold < 1:
                raise SettingsError("stage2_threshold must lie in (0, 1)")
        if self.deep_prompt and (self.stage2_p_a == "trained" or self.mixture is not None):
            raise SettingsError("deep_prompt needs input prompts: no stage2_p_a='trained', no mixture")
        if self.mixture is None and (self.mixture_feature is not None or self.mixture_layer is not None
                                     or self.mixture_l2):
            raise SettingsError("mixture_feature, mixture_layer and mixture_l2 need a mixture")
        if self.plan_target != "expert" and self.teacher_epochs < 1:
            raise SettingsError("a teacher needs teacher_epochs >= 1")
        if self.mixture_feature == "stage1" and self.mixture_layer not in (None, self.layer):
            raise SettingsError("a stage-1 mixture feature is read where stage 1 trained: mixture_layer None or layer")

    @property
    def mixture_block(self) -> int:
        return self.layer if self.mixture_layer is None else self.mixture_layer

    @property
    def needs(self) -> frozenset[Capability]:
        """What a backbone must be able to do to train these settings."""
        needs = {Capability.PREFIX_CACHE}
        if self.deep_prompt:
            needs.add(Capability.DEEP_PROMPTS)
        if self.stage1_readout == "prompt_rows":
            needs.add(Capability.PROMPT_ROW_READOUT)
        feature = self.mixture_feature or (self.mixture.feature if self.mixture is not None else None)
        if self.mixture is not None and feature in ("camera_columns", "camera_status", "cameras",
                                                    "camera_columns_ego"):
            needs.add(Capability.CAMERA_MEANS)
        if feature in ("camera_status", "camera_columns_ego"):
            needs.add(Capability.STATUS_ROWS)
        return frozenset(needs)


# the shared-shape fields research adds: configurations trained in one batch must agree on them too
RESEARCH_SHARED = ("stage1_readout", "deep_prompt", "mixture_layer")

_FLAT_GATE = ("apply_rule", "gate_threshold", "gate_l2")


def from_flat(overrides: dict[str, Any], base: ResearchSettings = ResearchSettings()) -> ResearchSettings:
    """Settings from overrides in the flat vocabulary of rounds 1-23: ``apply_rule="gate"`` with ``gate_threshold``
    and ``gate_l2`` for the gate (its stage 2 on every frame unless ``stage2_frames`` says otherwise, as it was then),
    ``prompt_mixture=K`` for the mixture; every other key a field of ResearchSettings."""
    rest = {k: v for k, v in overrides.items() if k not in (*_FLAT_GATE, "prompt_mixture")}
    if overrides.get("apply_rule", "always") == "gate":
        rest["gate"] = GateSettings(threshold=overrides.get("gate_threshold", 0.5), l2=overrides.get("gate_l2", 1e-2))
        rest.setdefault("stage2_frames", "all")
    elif any(k in overrides for k in ("gate_threshold", "gate_l2")):
        raise SettingsError("gate_threshold and gate_l2 need apply_rule='gate'")
    if overrides.get("prompt_mixture"):
        rest["mixture"] = MixtureSettings(k=overrides["prompt_mixture"])
        rest.setdefault("mixture_feature", "visual")  # the mixture of rounds 21 read the visual mean
    return dataclasses.replace(base, **rest)


# ------------------------------------------------------------------------------------------------ features
def _frame_rows(model: Backbone, emb, cache, layer: int, parts: tuple[str, ...]) -> torch.Tensor:
    cache = cache if cache is not None else model.cache_prefix(emb)
    out = []
    if "visual" in parts:
        out.append(cache.visual[layer])
    if "readout" in parts:
        out.append(model.run(emb, [], layer=layer, cache=cache, readout_only=True).readout)
    if "cameras" in parts:
        out.append(model.camera_means(emb).flatten(1))
    return torch.cat(out, dim=1)


def stage1_prompt_rows(model: Backbone, emb, p_a: torch.Tensor, n_reserved: int, layer: int, cache=None):
    """(B, d) h(P_A) read from P_A's own rows (which attend to the visual rows), P_B's rows left out."""
    slot = torch.zeros(1, n_reserved, p_a.shape[-1], device=p_a.device, dtype=p_a.dtype)
    out = model.run(emb, [p_a, slot], layer=layer, dropped_prompts=(1,), cache=cache, readout_only=True,
                    prompt_readout=True)
    return out.prompt_readout


register_feature("visual", lambda m, e, c, layer, p, n: _frame_rows(m, e, c, layer, ("visual",)))
register_feature("readout", lambda m, e, c, layer, p, n: _frame_rows(m, e, c, layer, ("readout",)))
register_feature("visual_readout", lambda m, e, c, layer, p, n: _frame_rows(m, e, c, layer, ("visual", "readout")))
register_feature("cameras", lambda m, e, c, layer, p, n: _frame_rows(m, e, c, layer, ("visual", "cameras")))
register_feature("stage1_prompt_rows", lambda m, e, c, layer, p, n: stage1_prompt_rows(m, e, p, n, layer, c))


# Issue 28 rounds 2-3 named the product's ``camera_status`` so before the product took it (camera_columns plus the
# ego-status and history rows); the name stays so their commands still mean what they ran as
register_feature("camera_columns_ego",
                 lambda m, e, c, layer, p, n: read_feature(m, e, c, "camera_status", layer))
assert FRONT_COLUMNS == 4  # camera_columns, the product's, pools the front camera in four column groups


# ------------------------------------------------------------------------------------------------- parts
def _knob(config: Config, name: str, default):
    return getattr(config.settings, name, default)


def research_init(rows: int, model: Backbone, inputs: RoadblockInputs, config: Config, role: str):
    """The product's N(0, init_scale^2) rows, or rows as long as the planner's own input rows (``token_norm``);
    stage 2's rows at every block with ``deep_prompt``."""
    deep = role == "p_b" and _knob(config, "deep_prompt", False)
    if not deep and _knob(config, "init", "normal") == "normal":
        return init_prompt(rows, model, config)
    shape = (1, model.n_layers, rows, model.d_model) if deep else (1, rows, model.d_model)
    x = torch.randn(*shape, generator=config.generator).to(device_of(model))
    if _knob(config, "init", "normal") == "token_norm":
        x = x / x.norm(dim=-1, keepdim=True) * inputs.emb.suffix.norm(dim=-1).mean()
    return torch.nn.Parameter(x * config.settings.init_scale)


def _ade(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    return torch.linalg.norm(pred[..., :2] - gt[..., :2], dim=-1).mean(dim=-1)


class _FrozenTrajectories:
    """The frozen planner's trajectories on a roadblock's training frames, computed once when a term needs them."""

    def __init__(self) -> None:
        self._by_inputs: dict[int, torch.Tensor] = {}

    def __call__(self, model: Backbone, inputs: RoadblockInputs, layer: int) -> torch.Tensor:
        key = id(inputs)
        if key not in self._by_inputs:
            self._by_inputs = {key: frozen_outputs(model, inputs, layer).trajectory}
        return self._by_inputs[key]


def research_stage1_step(frozen: _FrozenTrajectories):
    def step(model, inputs, p_as, configs, idx_per_config):
        keep = any(_knob(c, "stage1_keep", 0.0) > 0 for c in configs)
        prompt_rows = _knob(configs[0], "stage1_readout", "suffix") == "prompt_rows"
        if not keep and not prompt_rows:
            return supcon_step(model, inputs, p_as, configs, idx_per_config)
        shared = configs[0].settings
        rows = len(idx_per_config[0])
        slot_b = torch.zeros(1, shared.n, model.d_model, device=device_of(model))
        out = run_on(model, inputs, stacked(idx_per_config), [per_row(p_as, rows), slot_b], shared.layer,
                     dropped=(1,), readout_only=not keep, prompt_readout=prompt_rows)
        h = out.prompt_readout if prompt_rows else out.readout
        losses = [supcon_loss(h_c, inputs.challenging[idx], inputs.labels[idx], c.settings.tau,
                              c.settings.supcon_lambda)
                  for h_c, idx, c in zip(h.split(rows), idx_per_config, configs)]
        if keep:
            traj = frozen(model, inputs, shared.layer)
            losses = [loss + _knob(c, "stage1_keep", 0.0) * _ade(t, traj[idx]).mean() if _knob(c, "stage1_keep", 0.0)
                      else loss for loss, t, idx, c in zip(losses, out.trajectory.split(rows), idx_per_config, configs)]
        return losses
    return step


def research_stage2_step(frozen: _FrozenTrajectories):
    def step(model, inputs, state: Stage2State, configs: list[Stage2Config], idx_per_config):
        b = len(idx_per_config[0])
        out = stage2_forward(model, inputs, state, configs, idx_per_config)
        terms = []
        for c_i, (traj, h, h_ref, idx, c) in enumerate(zip(out.trajectory.split(b), out.readout.split(b),
                                                             state.h_refs, idx_per_config, configs)):
            t = stage2_terms(traj, h, h_ref[idx], idx, inputs, c)
            total = t.total
            if _knob(c.config, "extra_loss", "none") == "normal_consistency":
                _, _, normal = term_frames(inputs, idx, c)
                if normal.any():
                    ref = frozen(model, inputs, c.config.settings.layer)[idx]
                    total = total + _knob(c.config, "extra_weight", 0.0) * _ade(traj[normal], ref[normal]).mean()
            if state.mixtures is not None and _knob(c.config, "mixture_l2", 0.0):
                total = total + _knob(c.config, "mixture_l2", 0.0) * state.mixtures[c_i][0].pow(2).sum()
            terms.append(Stage2Terms(total, t.plan, t.direction, t.reg))
        return terms
    return step


def _gate_features(model, inputs, config: Config, p_a):
    s = config.settings
    if _knob(config, "gate_feature", "stage1") == "visual":
        return inputs.cache.visual[s.layer], "visual", None
    readout = _knob(config, "stage1_readout", "suffix")
    feature = f"stage1_{readout}"
    return read_feature(model, inputs.emb, inputs.cache, feature, s.layer, p_a, s.n), feature, p_a


def fit_research_gate(model, inputs, config: Config, p_a, parts: TrainingParts) -> Gate:
    """The gate the settings name: on h(P_A) (the suffix or P_A's rows; the soft prompt's from a stage 1 of its own)
    or on the frozen visual rows."""
    s, rule = config.settings, config.settings.gate
    if p_a is None and _knob(config, "gate_feature", "stage1") == "stage1":
        (p_a,), _ = train_stage1(model, inputs, [config], [parts.init(s.m, model, inputs, config, "p_a")],
                                 parts.stage1_step)
    features, feature, prompt = _gate_features(model, inputs, config, p_a)
    return fit_gate(features, inputs.challenging, feature, l2=rule.l2, layer=s.layer, prompt=prompt,
                    n_reserved=s.n if prompt is not None else 0, threshold=rule.threshold)


def research_gate(model, inputs, config: Config, p_a, parts: TrainingParts):
    """The gate before stage 2 and stage 2's frames; with ``stage2_frames="all"`` none yet (it is fitted after)."""
    if _knob(config, "stage2_frames", "gate_accepted") == "all":
        return None, None
    gate = fit_research_gate(model, inputs, config, p_a, parts)
    features = gate.features(model, inputs.emb, inputs.cache)
    bar = _knob(config, "stage2_threshold", None) or gate.threshold
    mask = gate.probability(features) > bar
    if _knob(config, "stage2_frames", "gate_accepted") == "gate_accepted_hard":
        mask = mask | ~inputs.challenging
    if not (mask & inputs.challenging).any():
        mask = torch.ones_like(mask)
    return gate, mask


def research_mixture_read(model, inputs, config: Config, p_a) -> MixtureRead:
    feature = _knob(config, "mixture_feature", None) or config.settings.mixture.feature
    layer = getattr(config.settings, "mixture_block", config.settings.layer)
    if feature != "stage1":
        return MixtureRead(feature, layer)
    if p_a is None:
        raise SettingsError("mixture_feature='stage1' for the soft prompt reads the P_A of its gate: it needs a gate "
                            "fitted before stage 2")
    return MixtureRead(f"stage1_{_knob(config, 'stage1_readout', 'suffix')}", layer, p_a, config.settings.n)


def research_parts() -> TrainingParts:
    frozen = _FrozenTrajectories()
    return TrainingParts(init=research_init, stage1_step=research_stage1_step(frozen),
                         stage2_step=research_stage2_step(frozen), gate=research_gate,
                         mixture_read=research_mixture_read)


def teacher_targets(model: Backbone, inputs: RoadblockInputs, epochs: int, seed: int, lr: float = 1e-3,
                    batch_size: int = 8) -> torch.Tensor:
    """(N, 8, 3) trajectories of a teacher on the training frames: a copy of the planner with every weight after
    its embedding trained on L_plan over those frames (Adam, ``epochs``), the distillation target of issue 28."""
    import copy

    from clap.train.batching import trajectory_ade

    tuned = copy.deepcopy(model).train()
    for p in tuned.parameters():
        p.requires_grad_(True)
    opt = torch.optim.Adam(tuned.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(seed + 104729)
    n = len(inputs)
    for _ in range(epochs):
        for idx in torch.randperm(n, generator=gen).split(batch_size):
            idx = idx.to(inputs.future.device)
            loss = trajectory_ade(tuned.run(inputs.emb.select(idx)).trajectory, inputs.future[idx]).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    tuned.eval()
    with torch.no_grad():
        out = torch.cat([tuned.run(inputs.emb.select(idx)).trajectory for idx in
                         torch.arange(n, device=inputs.future.device).split(256)])
    return out.to(inputs.future.dtype)


def _with_targets(model: Backbone, inputs: RoadblockInputs, settings: ClapSettings) -> RoadblockInputs:
    target = getattr(settings, "plan_target", "expert")
    if target == "expert":
        return inputs
    teacher = teacher_targets(model, inputs, settings.teacher_epochs, settings.seed)
    future = teacher if target == "teacher" else (teacher + inputs.future) / 2
    return dataclasses.replace(inputs, future=future)


def train_variants(model: Backbone, inputs: RoadblockInputs, settings_list: list[ClapSettings], recipe: str):
    """The product's ``train_methods`` with the research parts, plus the gates fitted after stage 2."""
    from clap.train.batching import check_batchable

    targets = {(getattr(s, "plan_target", "expert"), getattr(s, "teacher_epochs", 0), s.seed) for s in settings_list}
    if len(targets) > 1:
        raise SettingsError("configurations trained in one batch must share plan_target, teacher_epochs and seed")
    inputs = _with_targets(model, inputs, settings_list[0])
    if recipe == "low_rank_adapter":
        return [train_adapter(model, inputs, s, _adapter_extra(model, inputs, s),
                              *adapter_gate(model, inputs, s, research_parts())) for s in settings_list]
    check_batchable(settings_list, RESEARCH_SHARED + ("m", "n", "stage1_epochs", "stage2_epochs", "batch_size",
                                                      "layer", "stage2_p_a", "mixture"))
    first = settings_list[0]
    block = getattr(first, "mixture_block", first.layer)
    if first.mixture is not None and not 0 <= block < model.n_layers:
        raise SettingsError(f"mixture_layer {block} outside the planner's blocks 0..{model.n_layers - 1}")
    parts = research_parts()
    psets = train_methods(model, inputs, settings_list, recipe, parts)
    out = []
    for pset, s in zip(psets, settings_list):
        if s.gate is not None and getattr(s, "stage2_frames", "gate_accepted") == "all":
            # the late gate reads stage 1's P_A (kept beside a trained-on prompt) from a generator of its own
            p_a = pset.stage1_p_a if pset.stage1_p_a is not None else (pset.prompts[0] if len(pset.prompts) == 2
                                                                         else None)
            config = Config(s, torch.Generator().manual_seed(s.seed + 7919))
            pset = dataclasses.replace(pset, gate=fit_research_gate(model, inputs, config, p_a, parts))
        out.append(pset)
    return out


def _adapter_extra(model: Backbone, inputs: RoadblockInputs, settings: ClapSettings):
    """The adapter's research term: with ``extra_loss="normal_consistency"``, ``extra_weight`` times the ADE between
    the adapted and the frozen trajectories on the batch's normal frames (None: the product's adapter)."""
    if getattr(settings, "extra_loss", "none") != "normal_consistency":
        return None
    with torch.no_grad():
        ref = frozen_outputs(model, inputs, settings.layer).trajectory

    def term(traj: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        normal = ~inputs.challenging[idx]
        if not normal.any():
            return traj.sum() * 0
        return settings.extra_weight * _ade(traj[normal], ref[idx][normal]).mean()
    return term


def train_variant(model: Backbone, inputs: RoadblockInputs, settings: ClapSettings, recipe: str):
    return train_variants(model, inputs, [settings], recipe)[0]


# ----------------------------------------------------------------------------------------- stage 1 alone
def stage1_config(settings: ClapSettings, seed: int | None = None) -> Config:
    return Config(settings, torch.Generator().manual_seed(settings.seed if seed is None else seed))


def initial_p_a(model: Backbone, inputs: RoadblockInputs, settings: ClapSettings, seed: int | None = None):
    """The P_A stage 1 starts from (the control of an untrained P_A)."""
    return research_init(settings.m, model, inputs, stage1_config(settings, seed), "p_a").detach()


def train_p_a(model: Backbone, inputs: RoadblockInputs, settings: ClapSettings, seed: int | None = None):
    """Stage 1 alone with the research knobs (stage1_keep, stage1_readout, init): (P_A, per-epoch losses)."""
    config = stage1_config(settings, seed)
    parts = research_parts()
    (p_a,), (losses,) = train_stage1(model, inputs, [config], [parts.init(settings.m, model, inputs, config, "p_a")],
                                     parts.stage1_step)
    return p_a, losses


@torch.no_grad()
def stage1_features(model: Backbone, inputs: RoadblockInputs, p_a: torch.Tensor, settings: ClapSettings):
    """(N, d) h(P_A) on ``inputs`` as stage 1 reads it (the suffix rows, or P_A's own rows)."""
    feature = f"stage1_{getattr(settings, 'stage1_readout', 'suffix')}"
    return read_feature(model, inputs.emb, inputs.cache, feature, settings.layer, p_a, settings.n)
