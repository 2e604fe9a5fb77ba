"""The per-frame application rule: fitted from training frames, stored with the prompts, applied per frame."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from clap.catalog import Catalog
from clap.evaluate.predict import predict_frames
from clap.methods.settings import ClapSettings, GateSettings
from clap.prompting.prompt_set import load_prompts, store_prompts
from clap.train.batching import prepare
from clap.train.gate import fit_gate
from clap.train.recipes import train_method
from tests.fakes.planners import CFG, fake_data, random_planner


def test_a_gate_separates_separable_frames_even_when_one_class_dominates():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(200, 8, generator=gen)
    y = x[:, 2] + 0.5 * x[:, 5] > 1.0  # about 1 in 5 positive
    gate = fit_gate(x, y, "visual")
    acc = (gate.accept(x) == y).float().mean().item()
    assert acc > 0.95 and gate.accept(x)[y].float().mean() > 0.9


def _inputs(model, n=12):
    data = fake_data(n)
    idx = np.arange(n)
    challenging = torch.tensor([i % 3 == 0 for i in idx])
    return data, prepare(model, model.inputs(data, idx), data.future, challenging, challenging.long())


def test_gated_prompts_reach_only_accepted_frames_and_round_trip(tmp_path):
    model = random_planner(0)
    data, inputs = _inputs(model)
    settings = ClapSettings(m=3, n=2, stage1_epochs=2, stage2_epochs=2, gate=GateSettings(threshold=0.45))
    before = model.weights_hash()
    pair = train_method(model, inputs, settings, "clap_paper")
    assert model.weights_hash() == before
    assert pair.gate is not None and pair.gate.feature == "stage1_suffix" and pair.gate.threshold == 0.45
    torch.testing.assert_close(pair.gate.prompt, pair.prompts[0])
    back = load_prompts(Catalog(tmp_path / "c"), store_prompts(Catalog(tmp_path / "c"), pair), "clap_paper")
    assert back.gate is not None and back.gate.feature == pair.gate.feature
    torch.testing.assert_close(back.gate.weight, pair.gate.weight)
    gated = predict_frames(model, data, back, settings.layer)
    always = predict_frames(model, data, dataclasses.replace(back, gate=None), settings.layer)
    frozen = predict_frames(model, data, None, settings.layer)
    on = gated.applied
    assert on is not None and on.dtype == bool and on.any() and (~on).any()
    np.testing.assert_allclose(gated.trajectory[on], always.trajectory[on], atol=1e-6)
    np.testing.assert_allclose(gated.trajectory[~on], frozen.trajectory[~on], atol=1e-6)
    # predict_frames reuses one prefix pass for all three forwards: the same as full forwards without a cache
    with torch.no_grad():
        emb = model.embed(model.inputs(data, np.arange(len(data))))
        full = model.run(emb, list(back.prompts), layer=settings.layer).trajectory.numpy()
        bare = model.run(emb, [], layer=settings.layer).trajectory.numpy()
    np.testing.assert_allclose(always.trajectory, full, atol=1e-5)
    np.testing.assert_allclose(frozen.trajectory, bare, atol=1e-5)
    assert np.array_equal(on, back.gate.accept(back.gate.features(model, emb)).numpy())


def test_the_soft_prompt_can_be_given_the_same_rule():
    model = random_planner(1)
    _, inputs = _inputs(model)
    s = ClapSettings(m=3, n=2, stage1_epochs=1, stage2_epochs=1, gate=GateSettings())
    pair = train_method(model, inputs, s, "soft_prompt")
    assert len(pair.prompts) == 1 and pair.gate is not None
    # the soft prompt has no P_A of its own: its gate reads one stage 1 trained for the gate only
    assert pair.gate.prompt.shape == (1, 3, CFG.d_model) and pair.gate.n_reserved == 2
    assert pair.gate.weight.shape == (CFG.d_model,)


def test_a_stricter_threshold_accepts_a_subset_and_is_stored_with_the_gate(tmp_path):
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(120, 6, generator=gen)
    y = x[:, 0] + 0.3 * torch.randn(120, generator=gen) > 0.4
    loose, strict = fit_gate(x, y, "visual"), fit_gate(x, y, "visual", threshold=0.9)
    a, b = loose.accept(x), strict.accept(x)
    assert bool((b <= a).all()) and b.sum() < a.sum()
    back = type(strict).from_tensors("visual", strict.tensors())
    assert back.threshold == 0.9 and torch.equal(back.accept(x), b)


def test_the_gate_penalty_comes_from_the_settings():
    model = random_planner(1)
    _, inputs = _inputs(model)
    base = ClapSettings(m=3, n=2, stage1_epochs=1, stage2_epochs=1, gate=GateSettings())
    for recipe in ("clap_paper", "soft_prompt"):
        weak = train_method(model, inputs, base, recipe).gate
        strong = train_method(model, inputs, dataclasses.replace(base, gate=GateSettings(l2=10.0)), recipe).gate
        assert strong.weight.norm() < 0.5 * weak.weight.norm()
        # the gate is the logistic regression on h(P_A) with the default penalty
        from clap.prompting.features import stage1_view

        features = stage1_view(model, inputs.emb, weak.prompt, weak.n_reserved, weak.layer, inputs.cache)
        with_default = fit_gate(features, inputs.challenging, "stage1_suffix")
        torch.testing.assert_close(weak.weight, with_default.weight)
