"""The methods that train prompts for one roadblock: CLAP as the paper specifies it, its ablations, and the
unconstrained soft prompt, all on the same frames with the same budget."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import torch

from clap.planner.reference import ReferencePlanner
from clap.train.settings import ClapSettings
from clap.train.stages import RoadblockInputs, directions, init_prompt, random_directions, readout_without_b, stage1, stage2

METHODS = ("clap_paper", "clap_paper_no_stage1", "clap_paper_random_dir", "soft_prompt")


@dataclass(frozen=True)
class PromptPair:
    method: str
    prompts: tuple[torch.Tensor, ...]  # spliced in order: (P_A, P_B) or (P,) for the soft prompt
    d_star: torch.Tensor | None  # (k, d)
    losses: dict[str, list[float]] = field(default_factory=dict)
    seconds: float = 0.0


def train_method(model: ReferencePlanner, inputs: RoadblockInputs, settings: ClapSettings, method: str) -> PromptPair:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    before = model.weights_hash()
    gen = torch.Generator().manual_seed(settings.seed)
    t0 = time.perf_counter()
    losses: dict[str, list[float]] = {}
    if method == "soft_prompt":
        # one prompt of m + n rows on L_plan only, for the stage-2 budget plus stage 1's epochs
        budget = dataclasses.replace(settings, stage2_epochs=settings.stage1_epochs + settings.stage2_epochs)
        p, log = stage2(model, inputs, None, None, budget, gen, 0.0, 0.0, rows=settings.m + settings.n)
        prompts, d_star, losses["plan"] = (p,), None, log.plan
    else:
        if method == "clap_paper_no_stage1":
            p_a = init_prompt(settings.m, model, inputs, settings, gen).detach()
        else:
            p_a, losses["supcon"] = stage1(model, inputs, settings, gen)
        if method == "clap_paper_no_stage1":
            d_star, lam_dir = None, 0.0
        elif method == "clap_paper_random_dir":
            d_star, lam_dir = random_directions(settings.k_dirs, model.d_model, gen), settings.lambda_dir
        else:
            h = readout_without_b(model, inputs, p_a, settings)
            d_star, lam_dir = directions(h, inputs.challenging, settings.k_dirs), settings.lambda_dir
        p_b, log = stage2(model, inputs, p_a, d_star, settings, gen, lam_dir, settings.lambda_reg)
        prompts = (p_a, p_b)
        losses.update(plan=log.plan, direction=log.direction, reg=log.reg, total=log.total)
    if model.weights_hash() != before:
        raise RuntimeError("the frozen planner's weights changed during prompt training")
    return PromptPair(method, prompts, d_star, losses, time.perf_counter() - t0)


@torch.no_grad()
def apply_prompts(model: ReferencePlanner, batch: dict[str, torch.Tensor], pair: PromptPair | None,
                  settings: ClapSettings) -> torch.Tensor:
    """(B, 8, 3) trajectories with the roadblock's prompts spliced in (None: the frozen planner)."""
    emb = model.embed(batch)
    if pair is None:
        return model.run(emb).trajectory
    return model.run(emb, list(pair.prompts), layer=settings.layer).trajectory
