"""Deep prompts (rows of their own at the input of every block): the same planner, prefix cache and training."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from clap.train.methods import train_method
from clap.train.settings import ClapSettings
from clap.train.stages import prepare
from tests.test_planner import fake_data, random_planner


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
    emb = model.embed(data.batch(np.arange(4)))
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
    from clap.planner.backbone import Embedded

    return Embedded(emb.prefix[:1], emb.suffix[:1], emb.n_queries, emb.base[:1])


def test_a_deep_prompt_runs_the_same_with_the_prefix_cache_and_reaches_every_block():
    model = random_planner(1, frozen=True)
    data = fake_data(6)
    emb = model.embed(data.batch(np.arange(6)))
    deep = torch.randn(1, model.n_layers, 4, model.d_model, requires_grad=True)
    full = model.run(emb, [deep])
    cached = model.run(emb, [deep], cache=model.cache_prefix(emb))
    torch.testing.assert_close(cached.trajectory, full.trajectory, atol=1e-5, rtol=1e-5)
    full.trajectory.square().sum().backward()
    per_block = deep.grad.abs().sum(dim=(0, 2, 3))
    assert (per_block > 0).all()  # every block's rows move the trajectory
    with pytest.raises(ValueError, match="one set of rows per block"):
        model.run(emb, [torch.randn(1, model.n_layers + 1, 4, model.d_model)])


@pytest.mark.parametrize("method", ["clap_paper", "soft_prompt"])
def test_stage_2_trains_a_deep_p_b_and_leaves_the_planner_frozen(method):
    model = random_planner(2, frozen=True)
    data = fake_data(12)
    idx = np.arange(12)
    challenging = torch.tensor([i % 3 == 0 for i in idx])
    inputs = prepare(model, data.batch(idx), data.future, challenging, challenging.long())
    before = model.weights_hash()
    pair = train_method(model, inputs, ClapSettings(m=3, n=2, stage1_epochs=2, stage2_epochs=3, deep_prompt=True),
                        method)
    assert model.weights_hash() == before
    trained = pair.prompts[-1]
    rows = 2 if method == "clap_paper" else 5
    assert trained.shape == (1, model.n_layers, rows, model.d_model)
    if method == "clap_paper":
        assert pair.prompts[0].dim() == 3  # P_A stays an input prompt: stage 1 reads block `layer`
