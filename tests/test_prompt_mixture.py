"""The frame-conditioned prompt: a per-frame mixture of basis prompts, trained in stage 2, stored with the pair and
applied at prediction from the frame's own inputs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from clap.catalog import Catalog
from clap.evaluate.predict import predict_frames
from clap.train.artifacts import load_prompts, store_prompts
from clap.train.methods import train_method
from clap.train.settings import ClapSettings
from clap.train.stages import frame_feature, mixed_prompt, prepare, stage1_view, stage2, stage2_batched
from tests.test_planner import fake_data, random_planner

N = 24
FAST = ClapSettings(m=4, n=4, stage1_epochs=4, stage2_epochs=30, batch_size=24, lr=3e-2, tau=0.5, init_scale=0.1)


@pytest.fixture(scope="module")
def setup():
    model = random_planner(0, frozen=True)
    data = fake_data(N, seed=2)
    challenging = torch.zeros(N, dtype=torch.bool)
    challenging[::2] = True
    future = data.future.clone()
    # half the hard frames brake and half speed up: no one constant prompt can serve both
    future[0::4, :, 0] *= 0.3
    future[2::4, :, 0] *= 1.6
    labels = challenging.long()
    return model, data, prepare(model, data.batch(np.arange(N)), future, challenging, labels), future


def test_mixed_prompt_is_the_base_at_zero_weight_and_adds_each_frames_mixture():
    g = torch.Generator().manual_seed(0)
    base, basis = torch.randn(1, 3, 8, generator=g), torch.randn(2, 3, 8, generator=g)
    z = torch.randn(5, 6, generator=g)
    torch.testing.assert_close(mixed_prompt(base, torch.zeros(6, 2), basis, z), base.expand(5, -1, -1))
    weight = torch.randn(6, 2, generator=g)
    got = mixed_prompt(base, weight, basis, z)
    coeff = z @ weight
    for i in range(5):
        torch.testing.assert_close(got[i], base[0] + coeff[i, 0] * basis[0] + coeff[i, 1] * basis[1])


@pytest.mark.parametrize("method", ["soft_prompt", "clap_paper"])
def test_a_mixture_fits_frames_a_constant_prompt_cannot(setup, method):
    model, _, inputs, _ = setup
    # CLAP with P_A trained on, so both move 8 rows
    settings = dataclasses.replace(FAST, stage2_epochs=60, lr=1e-1,
                                   stage2_p_a="trained" if method == "clap_paper" else "frozen")
    constant = train_method(model, inputs, settings, method)
    mixed = train_method(model, inputs, dataclasses.replace(settings, prompt_mixture=4), method)
    assert constant.mixture is None and mixed.mixture is not None
    assert mixed.mixture.weight.abs().max() > 0  # it moved off the constant prompt it started as
    assert mixed.losses["plan"][0] == pytest.approx(constant.losses["plan"][0], rel=1e-4)  # the same start
    assert mixed.losses["plan"][-1] < 0.95 * constant.losses["plan"][-1]


@pytest.mark.parametrize("method,feature,block", [("clap_paper", "visual", None), ("clap_paper", "stage1", None),
                                                  ("soft_prompt", "stage1", None), ("clap_paper", "readout", None),
                                                  ("soft_prompt", "visual_readout", 1), ("clap_paper", "readout", 1),
                                                  ("clap_paper", "camera_columns", None),
                                                  ("soft_prompt", "cameras", 1)])
def test_prediction_gives_each_frame_its_own_rows_and_survives_the_catalog(setup, tmp_path, method, feature, block):
    model, data, inputs, future = setup
    settings = dataclasses.replace(FAST, prompt_mixture=2, mixture_feature=feature, mixture_layer=block)
    if method == "clap_paper":
        settings = dataclasses.replace(settings, stage2_p_a="trained")
    elif feature == "stage1":  # the soft prompt's stage-1 feature reads the P_A of its early gate
        settings = dataclasses.replace(settings, apply_rule="gate", stage2_frames="gate_accepted")
    pair = train_method(model, inputs, settings, method)
    data = dataclasses.replace(data, future=future)
    got = predict_frames(model, data, dataclasses.replace(pair, gate=None), settings.layer)
    layer = settings.layer if block is None else block
    assert pair.mixture.layer == layer
    with torch.no_grad():  # by hand: each frame's rows from its own inputs, one frame at a time
        emb = model.embed(data.batch(np.arange(N)))
        if feature != "stage1":  # the frame's own rows, with no prompt; the readout from the full forward
            assert pair.mixture.feature == feature and pair.mixture.prompt is None
            parts = {"visual": [model.cache_prefix(emb).visual[layer]],
                     "readout": [model.run(emb, [], layer=layer).readout],
                     "cameras": [model.cache_prefix(emb).visual[layer], model.camera_means(emb).flatten(1)],
                     "camera_columns": [model.cache_prefix(emb).visual[layer],
                                        model.camera_means(emb, 4).flatten(1)]}
            feats = torch.cat(parts.get(feature) or [parts[f][0] for f in feature.split("_")], dim=1)
            assert pair.mixture.weight.shape[0] == feats.shape[1]
        else:  # h(P_A) with stage 1's P_A: the gate's, which CLAP's trained-on prompt no longer equals
            assert pair.mixture.feature == "stage1_suffix"
            p_a = pair.gate.prompt if pair.gate is not None else None
            if p_a is not None:
                torch.testing.assert_close(pair.mixture.prompt, p_a)
            assert not torch.equal(pair.mixture.prompt, pair.prompts[0][:, :settings.m])
            feats = stage1_view(model, emb, pair.mixture.prompt, settings.n, layer)
        rows = pair.mixture.prompt_rows(pair.prompts[0], feats)
        assert not torch.allclose(rows[0], rows[1])
        want = torch.stack([model.run(model.embed(data.batch([i])), [rows[i:i + 1]]).trajectory[0] for i in range(N)])
    np.testing.assert_allclose(got.trajectory, want.numpy(), rtol=0, atol=1e-5)
    constant = predict_frames(model, data, dataclasses.replace(pair, mixture=None, gate=None), settings.layer)
    assert np.abs(constant.trajectory - got.trajectory).max() > 1e-3

    back = load_prompts(Catalog(tmp_path / "cat"), store_prompts(Catalog(tmp_path / "cat"), pair), method)
    assert back.mixture.feature == pair.mixture.feature and back.mixture.layer == pair.mixture.layer
    np.testing.assert_allclose(predict_frames(model, data, dataclasses.replace(back, gate=None),
                                              settings.layer).trajectory, got.trajectory, rtol=0, atol=1e-6)


def test_mixture_settings_are_checked(setup):
    model, _, inputs, _ = setup
    with pytest.raises(ValueError, match="prompt_mixture"):
        ClapSettings(prompt_mixture=-1)
    with pytest.raises(ValueError, match="input prompts"):
        ClapSettings(prompt_mixture=2, deep_prompt=True)
    with pytest.raises(ValueError, match="mixture_feature needs"):
        ClapSettings(mixture_feature="stage1")
    for bad in ({"mixture_layer": 1}, {"mixture_l2": 0.1}):
        with pytest.raises(ValueError, match="need prompt_mixture"):
            ClapSettings(**bad)
    with pytest.raises(ValueError, match="must be >= 0"):
        ClapSettings(prompt_mixture=2, mixture_l2=-1.0)
    with pytest.raises(ValueError, match="where stage 1 trained it"):
        ClapSettings(prompt_mixture=2, mixture_feature="stage1", mixture_layer=1)
    with pytest.raises(ValueError, match="outside the planner's blocks"):  # refused before stage 1 trains
        train_method(model, inputs, dataclasses.replace(FAST, prompt_mixture=2, mixture_layer=model.n_layers),
                     "clap_paper")
    with pytest.raises(ValueError, match="P_A of its gate"):  # the soft prompt alone has no P_A to read with
        train_method(model, inputs, dataclasses.replace(FAST, prompt_mixture=2, mixture_feature="stage1"),
                     "soft_prompt")
    with pytest.raises(ValueError, match="stage2_batched"):
        stage2(model, inputs, None, None, dataclasses.replace(FAST, prompt_mixture=2), torch.Generator(), 0.0, 0.0,
               rows=4)


def test_stage2_alone_reads_the_feature_its_settings_name(setup):
    model, _, inputs, _ = setup
    settings = dataclasses.replace(FAST, stage2_epochs=1, prompt_mixture=2, mixture_feature="camera_columns")
    _, _, (mixture,) = stage2_batched(model, inputs, None, [None], [settings], [torch.Generator()], [0.0], [0.0],
                                      rows=4)
    want = frame_feature(model, inputs.emb, inputs.cache, "camera_columns", settings.layer)
    assert mixture.weight.shape == (want.shape[1], 2) and want.shape[1] == 9 * model.d_model
    torch.testing.assert_close(mixture.mean, want.mean(dim=0))
    with pytest.raises(ValueError, match="pass mixture_features"):
        stage2_batched(model, inputs, None, [None], [dataclasses.replace(settings, mixture_feature="stage1")],
                       [torch.Generator()], [0.0], [0.0], rows=4)


def test_the_l2_penalty_holds_the_mixture_weights_back(setup):
    model, _, inputs, _ = setup
    settings = dataclasses.replace(FAST, stage2_epochs=20, lr=1e-1, prompt_mixture=4)
    free = train_method(model, inputs, settings, "soft_prompt").mixture.weight.norm()
    held = train_method(model, inputs, dataclasses.replace(settings, mixture_l2=10.0), "soft_prompt").mixture.weight
    assert held.norm() < 0.5 * free
