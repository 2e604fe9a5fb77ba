"""Deep prompts (rows of their own at the input of every block, Capability.DEEP_PROMPTS): the reference planner
splices them as it does input prompts, with the prefix cache too."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from clap.planner.backbone import Capability
from tests.fakes.planners import fake_data, random_planner


def _block_inputs(model, emb, prompts):
    """The rows every block receives in a forward with ``prompts``."""
    seen = []
    hooks = [b.register_forward_pre_hook(lambda _m, args: seen.append(args[0].detach().clone())) for b in model.blocks]
    try:
        out = model.run(emb, prompts)
    finally:
        for h in hooks:
            h.remove()
    return out, seen


def test_a_deep_prompt_holding_the_rows_a_flat_prompt_reaches_gives_the_same_trajectory():
    model = random_planner(0, frozen=True)
    data = fake_data(4)
    emb = model.embed(model.inputs(data, np.arange(4)))
    p_a = torch.randn(1, 3, model.d_model)
    flat = torch.randn(1, 5, model.d_model)
    out, seen = _block_inputs(model, emb, [p_a, flat])
    start = emb.prefix.shape[1] + 3
    # what the flat prompt's rows are at each block's input; they depend on the frame, so take frame 0's
    deep = torch.stack([x[:1, start:start + 5] for x in seen], dim=1)
    again = model.run(_first(emb), [p_a, deep])
    torch.testing.assert_close(again.trajectory, out.trajectory[:1], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(again.readout, out.readout[:1], atol=1e-5, rtol=1e-5)


def _first(emb):
    return emb.select(torch.tensor([0]))


def test_a_deep_prompt_runs_the_same_with_the_prefix_cache_and_reaches_every_block():
    model = random_planner(1, frozen=True)
    data = fake_data(6)
    assert Capability.DEEP_PROMPTS in model.capabilities
    emb = model.embed(model.inputs(data, np.arange(6)))
    deep = torch.randn(1, model.n_layers, 4, model.d_model, requires_grad=True)
    full = model.run(emb, [deep])
    cached = model.run(emb, [deep], cache=model.cache_prefix(emb))
    torch.testing.assert_close(cached.trajectory, full.trajectory, atol=1e-5, rtol=1e-5)
    full.trajectory.square().sum().backward()
    per_block = deep.grad.abs().sum(dim=(0, 2, 3))
    assert (per_block > 0).all()  # every block's rows move the trajectory
    with pytest.raises(ValueError, match="one set of rows per block"):
        model.run(emb, [torch.randn(1, model.n_layers + 1, 4, model.d_model)])
