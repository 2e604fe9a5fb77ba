"""Several prompt configurations in one batched forward give each configuration's own run, and the cached,
batched step gives the losses and gradients of the plain full forward."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from clap.train.methods import METHODS, train_method, train_method_batched
from clap.train.settings import ClapSettings
from clap.train.stages import (init_prompt, prepare, readouts_without_b, stage1_step_losses, stage2_step_losses,
                               stage2_fixed)
from tests.test_planner import CFG, fake_data, random_planner

N_FRAMES = 20
# batch 8 of 20 frames: several steps an epoch and a shorter last one, so batch order matters
BASE = ClapSettings(m=4, n=3, stage1_epochs=3, stage2_epochs=4, batch_size=8, lr=1e-2, tau=0.5, init_scale=0.1)
SEEDS = [dataclasses.replace(BASE, seed=s) for s in (0, 1, 5)]
# configurations that differ in more than the seed; every difference is applied per configuration
MIXED = [
    dataclasses.replace(BASE, seed=3, lr=3e-3, lambda_dir=0.3, lambda_reg=0.02, init_scale=0.5, supcon_lambda=0.4),
    dataclasses.replace(BASE, seed=3, tau=0.2, k_dirs=2, normalise_h=True, init="token_norm"),
    dataclasses.replace(BASE, seed=8, extra_loss="normal_consistency", extra_weight=0.5),
    # a gate fitted before stage 2 picks that configuration's stage-2 frames; hinged L_dir
    dataclasses.replace(BASE, seed=4, apply_rule="gate", stage2_frames="gate_accepted", dir_margin=0.05,
                        normalise_h=True),
]

# the stage-1 trajectory term, L_plan on every stage-2 frame, and stage 2's frames picked by a gate at a bar of their
# own (accepted hard frames plus every normal frame), each per configuration
FRAMES = [
    dataclasses.replace(BASE, seed=2, stage1_keep=0.5, apply_rule="gate", gate_threshold=0.7, gate_l2=0.1,
                        stage2_frames="gate_accepted_hard", stage2_threshold=0.4, plan_frames="all"),
    dataclasses.replace(BASE, seed=6, apply_rule="gate", stage2_frames="gate_accepted", plan_frames="all"),
    dataclasses.replace(BASE, seed=6, stage1_keep=2.0),
]
# CLAP with P_A trained on in stage 2 (shared by a batch): seeds, one of them gated
TRAINED_A = [dataclasses.replace(BASE, seed=s, stage2_p_a="trained") for s in (0, 1)] + [
    dataclasses.replace(BASE, seed=7, stage2_p_a="trained", apply_rule="gate", stage2_frames="gate_accepted")]

# the trained prompt conditioned on the frame (a mixture of basis prompts) reading the visual rows or h(P_A): alone,
# gated, and with P_A trained on
MIXTURE = [dataclasses.replace(BASE, seed=1, prompt_mixture=2),
           dataclasses.replace(BASE, seed=9, prompt_mixture=2, lr=3e-3, apply_rule="gate",
                               stage2_frames="gate_accepted"),
           dataclasses.replace(BASE, seed=4, prompt_mixture=2, mixture_feature="stage1", apply_rule="gate",
                               stage2_frames="gate_accepted"),
           dataclasses.replace(BASE, seed=5, prompt_mixture=2, mixture_feature="visual_readout", mixture_l2=0.1)]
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
    return model, prepare(model, data.batch(np.arange(N_FRAMES)), future, challenging, labels)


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


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("configs", [SEEDS, MIXED, FRAMES, TRAINED_A, MIXTURE, MIXTURE_TRAINED_A],
                         ids=["seeds", "mixed", "frames", "trained_a", "mixture", "mixture_trained_a"])
def test_batched_configurations_equal_their_own_runs(setup, method, configs):
    model, inputs = setup
    if method == "soft_prompt" and configs in (TRAINED_A, MIXTURE_TRAINED_A):
        pytest.skip("the soft prompt has no P_A")
    batched = train_method_batched(model, inputs, configs, method)
    assert len(batched) == len(configs)
    for pair, settings in zip(batched, configs):
        _assert_same_pair(pair, train_method(model, inputs, settings, method))


def test_configurations_must_share_shapes_and_steps(setup):
    model, inputs = setup
    with pytest.raises(ValueError, match="share"):
        train_method_batched(model, inputs, [BASE, dataclasses.replace(BASE, m=5)], "clap_paper")
    with pytest.raises(ValueError, match="share"):
        train_method_batched(model, inputs, [BASE, dataclasses.replace(BASE, stage2_epochs=2)], "soft_prompt")
    with pytest.raises(ValueError, match="share"):
        train_method_batched(model, inputs, [BASE, dataclasses.replace(BASE, stage2_p_a="trained")], "clap_paper")
    with pytest.raises(ValueError, match="share"):
        train_method_batched(model, inputs, [BASE, dataclasses.replace(BASE, prompt_mixture=2)], "soft_prompt")


def _grads(losses, params):
    return torch.autograd.grad(sum(losses), params)


@pytest.mark.parametrize("cache_p_a", [True, False], ids=["prefix_and_p_a_cached", "prefix_cached"])
def test_one_cached_batched_step_equals_the_plain_full_forward(setup, cache_p_a):
    model, inputs = setup
    gens = [torch.Generator().manual_seed(s.seed) for s in MIXED]
    p_as = [init_prompt(BASE.m, model, inputs, s, g) for s, g in zip(MIXED, gens)]
    p_bs = [init_prompt(BASE.n, model, inputs, s, g) for s, g in zip(MIXED, gens)]
    idx_per_config = [torch.randperm(N_FRAMES, generator=g)[:BASE.batch_size] for g in gens]

    stage1_batched = stage1_step_losses(model, inputs, p_as, MIXED, idx_per_config)
    grads1_batched = _grads(stage1_batched, p_as)

    d_stars = [torch.linalg.qr(torch.randn(CFG.d_model, s.k_dirs, generator=g))[0].T for s, g in zip(MIXED, gens)]
    h_refs = readouts_without_b(model, inputs, [p.detach() for p in p_as], BASE)
    fixed = stage2_fixed(model, inputs, [p.detach() for p in p_as], d_stars, MIXED, [s.lambda_dir for s in MIXED],
                         [s.lambda_reg for s in MIXED], h_refs, cache_p_a=cache_p_a)
    assert fixed.frozen_traj is not None  # MIXED[2]'s normal-consistency term is in the total
    assert (fixed.through_p_a is not None) == cache_p_a
    stage2_batched = stage2_step_losses(model, inputs, p_as, p_bs, MIXED, idx_per_config, fixed)
    grads2_batched = _grads([terms[0] for terms in stage2_batched], p_bs)

    for c, (settings, idx) in enumerate(zip(MIXED, idx_per_config)):
        # configuration c on its own, with nothing cached: the reference the batched, cached step must equal
        alone = dataclasses.replace(fixed, h_refs=[h_refs[c]], d_stars=[d_stars[c]], lambda_dirs=[settings.lambda_dir],
                                    lambda_regs=[settings.lambda_reg], through_p_a=None)
        (loss1,) = stage1_step_losses(model, inputs, [p_as[c]], [settings], [idx], use_cache=False)
        torch.testing.assert_close(stage1_batched[c], loss1, rtol=0, atol=1e-5)
        torch.testing.assert_close(grads1_batched[c], _grads([loss1], [p_as[c]])[0], rtol=0, atol=1e-5)
        (terms2,) = stage2_step_losses(model, inputs, [p_as[c]], [p_bs[c]], [settings], [idx], alone, use_cache=False)
        for got, want in zip(stage2_batched[c], terms2):
            torch.testing.assert_close(got, want, rtol=0, atol=1e-5)
        (grad_alone,) = _grads([terms2[0]], [p_bs[c]])
        assert grad_alone.abs().max() > 0
        torch.testing.assert_close(grads2_batched[c], grad_alone, rtol=0, atol=1e-5)



@pytest.mark.parametrize("cache_p_a", [True, False], ids=["prefix_and_p_a_cached", "prefix_cached"])
def test_a_cached_batched_step_with_prompt_mixtures_equals_the_plain_full_forward(setup, cache_p_a):
    model, inputs = setup
    gens = [torch.Generator().manual_seed(s.seed) for s in MIXED]
    p_as = [init_prompt(BASE.m, model, inputs, s, g).detach() for s, g in zip(MIXED, gens)]
    p_bs = [init_prompt(BASE.n, model, inputs, s, g) for s, g in zip(MIXED, gens)]
    mixtures = [(torch.nn.Parameter(torch.randn(CFG.d_model, 2, generator=g)),
                 torch.nn.Parameter(0.1 * torch.randn(2, BASE.n, CFG.d_model, generator=g))) for g in gens]
    idx_per_config = [torch.randperm(N_FRAMES, generator=g)[:BASE.batch_size] for g in gens]
    d_stars = [torch.linalg.qr(torch.randn(CFG.d_model, s.k_dirs, generator=g))[0].T for s, g in zip(MIXED, gens)]
    fixed = stage2_fixed(model, inputs, p_as, d_stars, MIXED, [s.lambda_dir for s in MIXED],
                         [s.lambda_reg for s in MIXED], cache_p_a=cache_p_a)
    fixed = dataclasses.replace(fixed, mixture_z=[torch.randn(N_FRAMES, CFG.d_model, generator=g) for g in gens])
    batched = stage2_step_losses(model, inputs, p_as, p_bs, MIXED, idx_per_config, fixed, mixtures=mixtures)
    params = [q for p, mix in zip(p_bs, mixtures) for q in (p, *mix)]
    grads = _grads([terms[0] for terms in batched], params)
    for c, (settings, idx) in enumerate(zip(MIXED, idx_per_config)):
        alone = dataclasses.replace(fixed, h_refs=[fixed.h_refs[c]], d_stars=[d_stars[c]],
                                    lambda_dirs=[settings.lambda_dir], lambda_regs=[settings.lambda_reg],
                                    through_p_a=None, mixture_z=[fixed.mixture_z[c]])
        (terms,) = stage2_step_losses(model, inputs, [p_as[c]], [p_bs[c]], [settings], [idx], alone,
                                      use_cache=False, mixtures=[mixtures[c]])
        for got, want in zip(batched[c], terms):
            torch.testing.assert_close(got, want, rtol=0, atol=1e-5)
        want_grads = _grads([terms[0]], [p_bs[c], *mixtures[c]])
        assert want_grads[2].abs().max() > 0  # the basis prompts are trained too
        for got, want in zip(grads[3 * c:3 * c + 3], want_grads):
            torch.testing.assert_close(got, want, rtol=0, atol=1e-5)
