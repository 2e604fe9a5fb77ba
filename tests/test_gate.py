"""The per-frame application rule: fitted from training frames, stored with the prompts, applied per frame."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from clap.catalog import Catalog
from clap.evaluate.predict import predict_frames
from clap.train.artifacts import load_prompts, store_prompts
from clap.train.gate import fit_gate
from clap.train.methods import train_method
from clap.train.settings import ClapSettings
from clap.train.stages import prepare
from tests.test_planner import CFG, fake_data, random_planner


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
    return data, prepare(model, data.batch(idx), data.future, challenging, challenging.long())


def test_gated_prompts_reach_only_accepted_frames_and_round_trip(tmp_path):
    model = random_planner(0)
    data, inputs = _inputs(model)
    settings = ClapSettings(m=3, n=2, stage1_epochs=2, stage2_epochs=2, apply_rule="gate", gate_feature="stage1",
                            stage1_readout="prompt_rows")
    before = model.weights_hash()
    pair = train_method(model, inputs, settings, "clap_paper")
    assert model.weights_hash() == before
    assert pair.gate is not None and pair.gate.feature == "stage1_prompt_rows"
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
        emb = model.embed(data.batch(np.arange(len(data))))
        full = model.run(emb, list(back.prompts), layer=settings.layer).trajectory.numpy()
        bare = model.run(emb, [], layer=settings.layer).trajectory.numpy()
    np.testing.assert_allclose(always.trajectory, full, atol=1e-5)
    np.testing.assert_allclose(frozen.trajectory, bare, atol=1e-5)
    assert np.array_equal(on, back.gate.accept(back.gate.features(model, emb)).numpy())


def test_the_soft_prompt_can_be_given_the_same_rule():
    model = random_planner(1)
    _, inputs = _inputs(model)
    for feature in ("stage1", "visual"):
        s = ClapSettings(m=3, n=2, stage1_epochs=1, stage2_epochs=1, apply_rule="gate", gate_feature=feature)
        pair = train_method(model, inputs, s, "soft_prompt")
        assert len(pair.prompts) == 1 and pair.gate is not None
        assert (pair.gate.prompt is None) == (feature == "visual")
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
    base = ClapSettings(m=3, n=2, stage1_epochs=1, stage2_epochs=1, apply_rule="gate", gate_feature="visual")
    weak = train_method(model, inputs, base, "soft_prompt").gate
    strong = train_method(model, inputs, dataclasses.replace(base, gate_l2=10.0), "soft_prompt").gate
    assert strong.weight.norm() < 0.5 * weak.weight.norm()
    with_default = fit_gate(inputs.cache.visual[base.layer], inputs.challenging, "visual")
    torch.testing.assert_close(weak.weight, with_default.weight)
    # the stage-1 feature, on both the early and the late path
    for frames in ("all", "gate_accepted"):
        s = dataclasses.replace(base, gate_feature="stage1", stage2_frames=frames)
        weak = train_method(model, inputs, s, "clap_paper").gate
        strong = train_method(model, inputs, dataclasses.replace(s, gate_l2=10.0), "clap_paper").gate
        assert strong.weight.norm() < 0.5 * weak.weight.norm()
