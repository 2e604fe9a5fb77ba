"""Several prompt configurations in one batched forward give each configuration's own run, and the cached,
batched step gives the losses and gradients of the plain full forward."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from clap.methods.registry import PROMPT_RECIPES
from clap.methods.settings import ClapSettings, GateSettings, MixtureSettings
from clap.train.batching import Config, init_prompt, prepare
from clap.train.recipes import train_method, train_methods
from clap.train.stage1 import readouts_without_p_b, supcon_step
from clap.train.stage2 import Stage2Config, Stage2State, stage2_state, stage2_step
from tests.fakes.planners import CFG, fake_data, random_planner

N_FRAMES = 20
# batch 8 of 20 frames: several steps an epoch and a shorter last one, so batch order matters
BASE = ClapSettings(m=4, n=3, stage1_epochs=3, stage2_epochs=4, batch_size=8, lr=1e-2, tau=0.5, init_scale=0.1)
SEEDS = [dataclasses.replace(BASE, seed=s) for s in (0, 1, 5)]
# configurations that differ in more than the seed; every difference is applied per configuration
MIXED = [
    dataclasses.replace(BASE, seed=3, lr=3e-3, lambda_dir=0.3, lambda_reg=0.02, init_scale=0.5, supcon_lambda=0.4),
    dataclasses.replace(BASE, seed=3, tau=0.2, k_dirs=2, normalise_h=True),
    # a gate fitted before stage 2 picks that configuration's stage-2 frames; hinged L_dir
    dataclasses.replace(BASE, seed=4, gate=GateSettings(), dir_margin=0.05, normalise_h=True),
]
# L_plan on every stage-2 frame, and gates of their own threshold and penalty, each per configuration
FRAMES = [
    dataclasses.replace(BASE, seed=2, gate=GateSettings(threshold=0.7, l2=0.1), plan_frames="all"),
    dataclasses.replace(BASE, seed=6, gate=GateSettings(), plan_frames="all"),
    dataclasses.replace(BASE, seed=6),
]
# CLAP with P_A trained on in stage 2 (shared by a batch): seeds, one of them gated
TRAINED_A = [dataclasses.replace(BASE, seed=s, stage2_p_a="trained") for s in (0, 1)] + [
    dataclasses.replace(BASE, seed=7, stage2_p_a="trained", gate=GateSettings())]
# the trained prompt conditioned on the frame (a mixture of basis prompts): alone, gated, and with P_A trained on
MIX = MixtureSettings(k=2)
MIXTURE = [dataclasses.replace(BASE, seed=1, mixture=MIX),
           dataclasses.replace(BASE, seed=9, mixture=MIX, lr=3e-3, gate=GateSettings()),
           dataclasses.replace(BASE, seed=5, mixture=MIX, plan_frames="all")]
MIXTURE_TRAINED_A = [dataclasses.replace(s, stage2_p_a="trained") for s in MIXTURE]


@pytest.fixture(scope="module")
def setup():
    model = random_planner(0, frozen=True)
    data = fake_data(N_FRAMES, seed=2)
    challenging = torch.zeros(N_FRAMES, dtype=torch.bool)
    challenging[::3] = True
    future = data.future.clone()
    future[challenging, :, 0] *= 0.3
    labels = torch.where(challenging, torch.arange(N_FRAMES) % 2, torch.full((N_FRAMES,), 2))
    return model, prepare(model, model.inputs(data, np.arange(N_FRAMES)), future, challenging, labels)


def _assert_same_pair(batched, alone):
    assert batched.method == alone.method and len(batched.prompts) == len(alone.prompts)
    for a, b in zip(batched.prompts, alone.prompts):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-5)
    if alone.d_star is None:
        assert batched.d_star is None
    else:
        torch.testing.assert_close(batched.d_star, alone.d_star, rtol=0, atol=1e-5)
    assert (batched.gate is None) == (alone.gate is None)
    if alone.gate is not None:
        torch.testing.assert_close(batched.gate.weight, alone.gate.weight, rtol=0, atol=1e-4)
        torch.testing.assert_close(batched.gate.prompt, alone.gate.prompt, rtol=0, atol=1e-5)
    assert (batched.stage1_p_a is None) == (alone.stage1_p_a is None)
    if alone.stage1_p_a is not None:
        torch.testing.assert_close(batched.stage1_p_a, alone.stage1_p_a, rtol=0, atol=1e-5)
    assert (batched.mixture is None) == (alone.mixture is None)
    if alone.mixture is not None:
        torch.testing.assert_close(batched.mixture.weight, alone.mixture.weight, rtol=0, atol=1e-5)
        torch.testing.assert_close(batched.mixture.basis, alone.mixture.basis, rtol=0, atol=1e-5)
        assert batched.mixture.feature == alone.mixture.feature
    assert batched.losses.keys() == alone.losses.keys()
    for name, per_epoch in alone.losses.items():
        np.testing.assert_allclose(batched.losses[name], per_epoch, rtol=0, atol=1e-5, err_msg=name)


@pytest.mark.parametrize("method", PROMPT_RECIPES)
@pytest.mark.parametrize("configs", [SEEDS, MIXED, FRAMES, TRAINED_A, MIXTURE, MIXTURE_TRAINED_A],
                         ids=["seeds", "mixed", "frames", "trained_a", "mixture", "mixture_trained_a"])
def test_batched_configurations_equal_their_own_runs(setup, method, configs):
    model, inputs = setup
    if method == "soft_prompt" and configs in (TRAINED_A, MIXTURE_TRAINED_A):
        pytest.skip("the soft prompt has no P_A")
    batched = train_methods(model, inputs, configs, method)
    assert len(batched) == len(configs)
    for pair, settings in zip(batched, configs):
        _assert_same_pair(pair, train_method(model, inputs, settings, method))


def test_configurations_must_share_shapes_and_steps(setup):
    model, inputs = setup
    with pytest.raises(ValueError, match="share"):
        train_methods(model, inputs, [BASE, dataclasses.replace(BASE, m=5)], "clap_paper")
    with pytest.raises(ValueError, match="share"):
        train_methods(model, inputs, [BASE, dataclasses.replace(BASE, stage2_epochs=2)], "soft_prompt")
    with pytest.raises(ValueError, match="share"):
        train_methods(model, inputs, [BASE, dataclasses.replace(BASE, stage2_p_a="trained")], "clap_paper")
    with pytest.raises(ValueError, match="share"):
        train_methods(model, inputs, [BASE, dataclasses.replace(BASE, mixture=MIX)], "soft_prompt")


def _grads(losses, params):
    return torch.autograd.grad(sum(losses), params)


def _stage2(model, inputs, configs, p_as, p_bs, d_stars, mixtures=None, z=None, cache_p_a=True):
    """The batched stage 2 of ``configs`` at the given tensors, and each configuration on its own with nothing cached
    (the reference the batched, cached step must equal)."""
    stage2 = [Stage2Config(Config.of(s), p_b, p_a, d, s.lambda_dir, s.lambda_reg)
              for s, p_a, p_b, d in zip(configs, p_as, p_bs, d_stars)]
    state, _ = stage2_state(model, inputs, stage2, cache_p_a=cache_p_a)
    state = dataclasses.replace(state, prompts=p_bs, mixtures=mixtures, z=z)
    alone = [(c, Stage2State([p_bs[i]], None if mixtures is None else [mixtures[i]], None if z is None else [z[i]],
                             [state.h_refs[i]])) for i, c in enumerate(stage2)]
    return stage2, state, alone


@pytest.mark.parametrize("cache_p_a", [True, False], ids=["prefix_and_p_a_cached", "prefix_cached"])
def test_one_cached_batched_step_equals_the_plain_full_forward(setup, cache_p_a):
    model, inputs = setup
    configs = [Config.of(s) for s in MIXED]
    p_as = [init_prompt(BASE.m, model, c) for c in configs]
    p_bs = [init_prompt(BASE.n, model, c) for c in configs]
    idx_per_config = [torch.randperm(N_FRAMES, generator=c.generator)[:BASE.batch_size] for c in configs]

    stage1_batched = supcon_step(model, inputs, p_as, configs, idx_per_config)
    grads1_batched = _grads(stage1_batched, p_as)

    d_stars = [torch.linalg.qr(torch.randn(CFG.d_model, s.k_dirs, generator=c.generator))[0].T
               for s, c in zip(MIXED, configs)]
    stage2, state, alone = _stage2(model, inputs, MIXED, [p.detach() for p in p_as], p_bs, d_stars,
                                   cache_p_a=cache_p_a)
    assert (state.through_p_a is not None) == cache_p_a
    torch.testing.assert_close(torch.stack(state.h_refs),
                               torch.stack(readouts_without_p_b(model, inputs, [p.detach() for p in p_as], configs)))
    stage2_batched = stage2_step(model, inputs, state, stage2, idx_per_config)
    grads2_batched = _grads([terms.total for terms in stage2_batched], p_bs)

    for c, (config, idx) in enumerate(zip(configs, idx_per_config)):
        (loss1,) = supcon_step(model, inputs, [p_as[c]], [config], [idx], use_cache=False)
        torch.testing.assert_close(stage1_batched[c], loss1, rtol=0, atol=1e-5)
        torch.testing.assert_close(grads1_batched[c], _grads([loss1], [p_as[c]])[0], rtol=0, atol=1e-5)
        one, one_state = alone[c]
        (terms2,) = stage2_step(model, inputs, one_state, [one], [idx], use_cache=False)
        for name in ("total", "plan", "direction", "reg"):
            torch.testing.assert_close(getattr(stage2_batched[c], name), getattr(terms2, name), rtol=0, atol=1e-5)
        (grad_alone,) = _grads([terms2.total], [p_bs[c]])
        assert grad_alone.abs().max() > 0
        torch.testing.assert_close(grads2_batched[c], grad_alone, rtol=0, atol=1e-5)


@pytest.mark.parametrize("cache_p_a", [True, False], ids=["prefix_and_p_a_cached", "prefix_cached"])
def test_a_cached_batched_step_with_prompt_mixtures_equals_the_plain_full_forward(setup, cache_p_a):
    model, inputs = setup
    configs = [Config.of(s) for s in MIXED]
    p_as = [init_prompt(BASE.m, model, c).detach() for c in configs]
    p_bs = [init_prompt(BASE.n, model, c) for c in configs]
    g = [c.generator for c in configs]
    mixtures = [(torch.nn.Parameter(torch.randn(CFG.d_model, 2, generator=x)),
                 torch.nn.Parameter(0.1 * torch.randn(2, BASE.n, CFG.d_model, generator=x))) for x in g]
    idx_per_config = [torch.randperm(N_FRAMES, generator=x)[:BASE.batch_size] for x in g]
    d_stars = [torch.linalg.qr(torch.randn(CFG.d_model, s.k_dirs, generator=x))[0].T for s, x in zip(MIXED, g)]
    z = [torch.randn(N_FRAMES, CFG.d_model, generator=x) for x in g]
    stage2, state, alone = _stage2(model, inputs, MIXED, p_as, p_bs, d_stars, mixtures, z, cache_p_a)
    batched = stage2_step(model, inputs, state, stage2, idx_per_config)
    params = [q for p, mix in zip(p_bs, mixtures) for q in (p, *mix)]
    grads = _grads([terms.total for terms in batched], params)
    for c, idx in enumerate(idx_per_config):
        one, one_state = alone[c]
        (terms,) = stage2_step(model, inputs, one_state, [one], [idx], use_cache=False)
        for name in ("total", "plan", "direction", "reg"):
            torch.testing.assert_close(getattr(batched[c], name), getattr(terms, name), rtol=0, atol=1e-5)
        want_grads = _grads([terms.total], [p_bs[c], *mixtures[c]])
        assert want_grads[2].abs().max() > 0  # the basis prompts are trained too
        for got, want in zip(grads[3 * c:3 * c + 3], want_grads):
            torch.testing.assert_close(got, want, rtol=0, atol=1e-5)
