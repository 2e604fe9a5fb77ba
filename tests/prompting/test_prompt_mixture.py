"""The frame-conditioned prompt: a per-frame mixture of basis prompts, trained in stage 2, stored with the pair and
applied at prediction from the frame's own inputs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from clap.catalog import Catalog
from clap.evaluate.predict import predict_frames
from clap.methods.settings import ClapSettings, MixtureSettings, SettingsError
from clap.prompting.features import FRONT_COLUMNS, read_feature
from clap.prompting.mixture import mixed_prompt
from clap.prompting.prompt_set import load_prompts, store_prompts
from clap.train.batching import Config, init_prompt, prepare
from clap.train.recipes import train_method
from clap.train.stage2 import Stage2Config, train_stage2
from tests.fakes.planners import fake_data, random_planner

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
    return model, data, prepare(model, model.inputs(data, np.arange(N)), future, challenging, labels), future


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
    mixed = train_method(model, inputs, dataclasses.replace(settings, mixture=MixtureSettings(k=4)), method)
    assert constant.mixture is None and mixed.mixture is not None
    assert mixed.mixture.weight.abs().max() > 0  # it moved off the constant prompt it started as
    assert mixed.losses["plan"][0] == pytest.approx(constant.losses["plan"][0], rel=1e-4)  # the same start
    assert mixed.losses["plan"][-1] < 0.95 * constant.losses["plan"][-1]


@pytest.mark.parametrize("method,feature", [("clap_paper", "camera_status"), ("soft_prompt", "camera_status"),
                                            ("soft_prompt", "camera_columns")])
def test_prediction_gives_each_frame_its_own_rows_and_survives_the_catalog(setup, tmp_path, method, feature):
    model, data, inputs, future = setup
    settings = dataclasses.replace(FAST, mixture=MixtureSettings(k=2, feature=feature))
    if method == "clap_paper":
        settings = dataclasses.replace(settings, stage2_p_a="trained")
    pset = train_method(model, inputs, settings, method)
    data = dataclasses.replace(data, future=future)
    got = predict_frames(model, data, pset, settings.layer)
    assert pset.mixture.layer == settings.layer and pset.mixture.feature == feature
    assert pset.mixture.prompt is None  # it reads the frame's own rows, no prompt
    with torch.no_grad():  # by hand: each frame's rows from its own inputs, one frame at a time
        emb = model.embed(model.inputs(data, np.arange(N)))
        parts = [model.cache_prefix(emb).visual[settings.layer], model.camera_means(emb, FRONT_COLUMNS).flatten(1)]
        width = (1 + 4 + FRONT_COLUMNS) * model.d_model
        if feature == "camera_status":  # the ego-status row and the four history rows of the suffix
            parts.append(emb.suffix[:, 1:6].float().flatten(1))
            width += 5 * model.d_model
        feats = torch.cat(parts, dim=1)
        assert pset.mixture.weight.shape[0] == feats.shape[1] == width
        rows = pset.mixture.prompt_rows(pset.prompts[-1], feats)
        assert not torch.allclose(rows[0], rows[1])
        before = list(pset.prompts[:-1])
        want = torch.stack([model.run(model.embed(model.inputs(data, [i])), [*before, rows[i:i + 1]]).trajectory[0]
                            for i in range(N)])
    np.testing.assert_allclose(got.trajectory, want.numpy(), rtol=0, atol=1e-5)
    constant = predict_frames(model, data, dataclasses.replace(pset, mixture=None), settings.layer)
    assert np.abs(constant.trajectory - got.trajectory).max() > 1e-3

    back = load_prompts(Catalog(tmp_path / "cat"), store_prompts(Catalog(tmp_path / "cat"), pset), method)
    assert back.mixture.feature == pset.mixture.feature and back.mixture.layer == pset.mixture.layer
    np.testing.assert_allclose(predict_frames(model, data, back, settings.layer).trajectory, got.trajectory,
                               rtol=0, atol=1e-6)


def test_mixture_settings_are_checked(setup):
    model, _, inputs, _ = setup
    with pytest.raises(SettingsError, match="mixture.k"):
        MixtureSettings(k=0)
    with pytest.raises(SettingsError, match="mixture.feature must be one of camera_status, camera_columns"):
        MixtureSettings(feature="readout")
    with pytest.raises(SettingsError, match="mixture must be a MixtureSettings"):
        ClapSettings(mixture=2)
    # stage 2 on its own needs the features the mixture reads (the recipes read them with the stored reader)
    settings = dataclasses.replace(FAST, stage2_epochs=1, mixture=MixtureSettings(k=2))
    config = Config.of(settings)
    with pytest.raises(ValueError, match="mixture_features"):
        train_stage2(model, inputs, [Stage2Config(config, init_prompt(4, model, config))])
    features = read_feature(model, inputs.emb, inputs.cache, "camera_columns", settings.layer)
    _, _, (mixture,) = train_stage2(model, inputs, [Stage2Config(config, init_prompt(4, model, config),
                                                                 mixture_features=features)])
    assert mixture.weight.shape == (features.shape[1], 2)
    torch.testing.assert_close(mixture.mean, features.mean(dim=0))
