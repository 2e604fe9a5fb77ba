"""The prefix cache: computing the visual rows once gives the same outputs and gradients as the full forward."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.fixtures.backbone_contract import check_cached_equals_full
from tests.fakes.planners import CFG, fake_data, random_planner


@pytest.fixture
def model():
    return random_planner(1)


@pytest.mark.parametrize("masked, dropped", [((), ()), ((1,), ()), ((), (1,)), ((0,), ())])
def test_cached_equals_uncached_outputs_and_gradients(model, masked, dropped):
    emb = model.embed(fake_data().batch(np.arange(5)))
    check_cached_equals_full(model, emb, model.cache_prefix(emb), CFG.d_model, CFG.n_layers, masked, dropped)


def test_a_cache_can_be_sliced_to_a_sub_batch(model):
    emb = model.embed(fake_data().batch(np.arange(6)))
    cache = model.cache_prefix(emb)
    idx = torch.tensor([4, 1])
    sub = model.embed(fake_data().batch(idx.numpy()))
    prompt = torch.randn(1, 2, CFG.d_model)
    a = model.run(sub, [prompt], cache=cache.select(idx))
    b = model.run(sub, [prompt])
    torch.testing.assert_close(a.trajectory, b.trajectory, rtol=1e-5, atol=1e-5)


def test_the_cache_does_not_see_the_prompts(model):
    emb = model.embed(fake_data().batch(np.arange(3)))
    cache = model.cache_prefix(emb)
    for k in range(CFG.n_layers):
        with_prompt = model.run(emb, [torch.randn(1, 9, CFG.d_model)], layer=k).visual
        torch.testing.assert_close(cache.visual[k], with_prompt, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("use_cache", [False, True])
def test_readout_only_stops_early_with_the_same_readouts(model, use_cache):
    emb = model.embed(fake_data().batch(np.arange(4)))
    cache = model.cache_prefix(emb) if use_cache else None
    p_a, p_b = torch.randn(1, 3, CFG.d_model), torch.randn(1, 2, CFG.d_model)
    for layer in range(CFG.n_layers):
        full = model.run(emb, [p_a, p_b], layer=layer, dropped_prompts=(1,), cache=cache, prompt_readout=True)
        short = model.run(emb, [p_a, p_b], layer=layer, dropped_prompts=(1,), cache=cache, readout_only=True,
                          prompt_readout=True)
        assert short.trajectory is None
        torch.testing.assert_close(short.readout, full.readout)
        torch.testing.assert_close(short.prompt_readout, full.prompt_readout)


def test_prompt_rows_readout_is_frame_dependent_and_cache_independent(model):
    emb = model.embed(fake_data().batch(np.arange(4)))
    cache = model.cache_prefix(emb)
    p_a = torch.randn(1, 3, CFG.d_model)
    full = model.run(emb, [p_a], layer=0, prompt_readout=True)
    fast = model.run(emb, [p_a], layer=0, cache=cache, prompt_readout=True)
    torch.testing.assert_close(fast.prompt_readout, full.prompt_readout, rtol=1e-5, atol=1e-5)
    # P_A's rows attend to each frame's visual rows, so frames differ
    assert (full.prompt_readout[0] - full.prompt_readout[1]).abs().max() > 1e-4
    assert model.run(emb, [], layer=0, prompt_readout=True).prompt_readout is None
    assert model.run(emb, [p_a], layer=0).prompt_readout is None  # not asked for
