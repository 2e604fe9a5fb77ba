"""Training a roadblock's low-rank adapter (clap/prompting/adapter.py) on L_plan, the frozen weights untouched.

The budget is the soft prompt's: stage 1 + stage 2 epochs of Adam over the same training frames in mini-batches of
the run's size, L_plan over the frames ``plan_frames`` names. The update moves the visual rows too, so every step
runs the prefix again under the current update; only the embedding before block 0 (which no adapter touches) is
computed once per frame.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import torch

from clap.methods.settings import ClapSettings, SettingsError
from clap.planner.backbone import Backbone
from clap.prompting.adapter import LowRankAdapter
from clap.prompting.gate import Gate
from clap.prompting.prompt_set import PromptSet
from clap.train.batching import Config, RoadblockInputs, device_of, joint_batches, trajectory_ade


def _shapes(model: Backbone) -> list[tuple[int, int]]:
    """(d_out, d_in) of each target's weight in one block: q, k, v together, then the output projection."""
    d = model.d_model
    return [(3 * d, d), (d, d)]


def init_adapter(model: Backbone, rank: int, generator: torch.Generator) -> tuple[list, list]:
    """Per block and target, D ~ N(0, 1/d_in) and U = 0: the update starts at zero, the frozen planner."""
    device = device_of(model)
    down, up = [], []
    for _ in range(model.n_layers):
        down.append([torch.nn.Parameter((torch.randn(rank, d_in, generator=generator) / d_in ** 0.5).to(device))
                     for _, d_in in _shapes(model)])
        up.append([torch.nn.Parameter(torch.zeros(d_out, rank, device=device)) for d_out, _ in _shapes(model)])
    return down, up


def _adapter(down, up, scale: float) -> LowRankAdapter:
    return LowRankAdapter(tuple(tuple(d) for d in down), tuple(tuple(u) for u in up), scale)


# (the step's trajectories, their frame indices) -> a term added to the step's loss (research/engine.py's knobs)
ExtraTerm = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def train_adapter(model: Backbone, inputs: RoadblockInputs, settings: ClapSettings,
                  extra: ExtraTerm | None = None, gate: Gate | None = None,
                  frames: torch.Tensor | None = None) -> PromptSet:
    """With a ``gate`` (settings.gate), the adapter trains on the training frames it accepts (``frames``, a bool
    mask) and the set applies it to the frames the gate accepts at deployment; the others keep the frozen planner."""
    if settings.adapter is None:
        raise SettingsError("the low_rank_adapter recipe needs settings.adapter (its rank and scale)")
    if (gate is None) != (settings.gate is None) or (gate is None) != (frames is None):
        raise SettingsError("an adapter with settings.gate trains with its fitted gate and the frames it accepts")
    order = torch.arange(len(inputs), device=inputs.future.device) if frames is None else frames.nonzero()[:, 0]
    before = model.weights_hash()
    config = Config.of(settings)
    down, up = init_adapter(model, settings.adapter.rank, config.generator)
    opt = torch.optim.Adam([p for block in (*down, *up) for p in block], lr=settings.lr)
    plan_all = settings.plan_frames == "all"
    losses: list[float] = []
    t0 = time.perf_counter()
    for _ in range(settings.stage1_epochs + settings.stage2_epochs):
        total, count = 0.0, 0
        for (pos,) in joint_batches(len(order), settings.batch_size, [config]):
            idx = order[pos.to(order.device)]
            planned = torch.ones(len(idx), dtype=torch.bool, device=inputs.future.device) if plan_all \
                else inputs.challenging[idx]
            if not planned.any():
                continue
            emb = inputs.emb.select(idx)
            adapter = _adapter(down, up, settings.adapter.scale)
            cache = model.cache_prefix(emb, adapter=adapter)
            traj = model.run(emb, [], layer=settings.layer, cache=cache, adapter=adapter).trajectory
            plan = trajectory_ade(traj, inputs.future[idx])[planned].mean()
            loss = plan if extra is None else plan + extra(traj, idx)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total, count = total + plan.item() * int(planned.sum()), count + int(planned.sum())  # L_plan's log
        losses.append(total / count if count else 0.0)
    if model.weights_hash() != before:
        raise RuntimeError("the frozen planner's weights changed during adapter training")
    trained = _adapter([[t.detach() for t in d] for d in down], [[t.detach() for t in u] for u in up],
                       settings.adapter.scale)
    log = {"plan": losses} if frames is None else {"plan": losses, "stage2_frames": [float(len(order))]}
    return PromptSet("low_rank_adapter", (), None, log, time.perf_counter() - t0, gate=gate, adapter=trained)
