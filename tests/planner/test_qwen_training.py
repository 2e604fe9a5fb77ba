"""CLAP's recipes on tiny random Qwen2.5-VL and Qwen3-VL backbones, through the real frame encoder: the prefix
cache serves every training forward, the gradient reaches the prompt rows only, the weights hash never moves, and
what the backbone cannot do is refused before training with a line naming method, backbone and capability."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from clap.methods.registry import METHODS, Method
from clap.methods.settings import ClapSettings, GateSettings, MixtureSettings
from clap.planner.backbone import Capability, CapabilityError, require
from clap.planner.data import CameraSizes
from clap.train.batching import prepare
from clap.train.recipes import train_method
from tests.fakes.planners import D, fake_data, tiny_qwen_backbone, tiny_template

FAST = ClapSettings(m=3, n=2, stage1_epochs=2, stage2_epochs=2, batch_size=6, lr=1e-2, init_scale=0.1)


@pytest.fixture(scope="module", params=["qwen2_5_vl", "qwen3_vl"])
def setup(request):
    model = tiny_qwen_backbone(request.param)
    data = fake_data(12, seed=1, cfg=CameraSizes(tiny_template().front_hw, tiny_template().side_hw))
    challenging = torch.arange(12) % 3 == 0
    inputs = prepare(model, model.inputs(data, np.arange(12)), data.future, challenging, challenging.long())
    return model, data, inputs


def test_the_frame_encoder_writes_one_template_for_every_frame(setup):
    model, data, _ = setup
    batch = model.inputs(data, [0, 5], notice=[["stop_sign"], []])
    assert batch["input_ids"].shape[0] == 2 and batch["image_grid_thw"].shape == (8, 3)  # four cameras a frame
    ids = batch["input_ids"]
    assert ((ids == model.tokens.slot).sum(1) == 1).all() and ((ids == model.tokens.query).sum(1) == 4).all()
    assert not torch.equal(ids[0], ids[1])  # the notice and the ego status are text in each frame
    assert model.cameras == CameraSizes((32, 64), (16, 32))


def _spy_on_runs(model, monkeypatch):
    calls = []
    run = model.run

    def spy(emb, prompts=None, layer=None, masked_prompts=(), dropped_prompts=(), cache=None, readout_only=False,
            prompt_readout=False):
        calls.append(cache is not None)
        return run(emb, prompts, layer, masked_prompts, dropped_prompts, cache, readout_only, prompt_readout)

    monkeypatch.setattr(model, "run", spy)
    return calls


@pytest.mark.parametrize("method", ["soft_prompt", "clap_paper", "clap", "clap_gated"])
def test_every_training_forward_runs_from_the_prefix_cache_and_the_weights_stay_frozen(setup, monkeypatch, method):
    model, _, inputs = setup
    before = model.weights_hash()
    calls = _spy_on_runs(model, monkeypatch)
    spec = METHODS[method]
    pset = train_method(model, inputs, spec.settings(FAST), spec.recipe)
    assert calls and all(calls), f"{calls.count(False)} of {len(calls)} forwards ran without the prefix cache"
    assert model.weights_hash() == before
    assert not any(p.requires_grad for p in model.parameters())
    assert (pset.mixture is not None) == (method in ("clap", "clap_gated"))
    assert (pset.gate is not None) == (method == "clap_gated")


def test_the_gradient_reaches_the_prompt_rows_and_nothing_of_the_backbone(setup):
    model, _, inputs = setup
    idx = torch.arange(len(inputs))
    emb, cache = inputs.take(idx)
    p_a = torch.nn.Parameter(torch.randn(1, 3, D) * 0.1)
    p_b = torch.nn.Parameter(torch.randn(1, 2, D) * 0.1)
    out = model.run(emb, [p_a, p_b], cache=cache)
    (out.trajectory.square().mean() + out.readout.square().mean()).backward()
    assert p_a.grad.abs().sum() > 0 and p_b.grad.abs().sum() > 0
    assert all(p.grad is None for p in model.parameters())
    assert all(not k.requires_grad and not v.requires_grad for k, v in cache.kv)


def test_prompt_row_readout_is_the_same_with_the_prefix_cache(setup):
    model, _, inputs = setup
    emb, cache = inputs.take(torch.arange(4))
    p_a = torch.randn(1, 3, D)
    full = model.run(emb, [p_a], layer=0, prompt_readout=True)
    fast = model.run(emb, [p_a], layer=0, cache=cache, prompt_readout=True)
    torch.testing.assert_close(fast.prompt_readout, full.prompt_readout, rtol=1e-5, atol=1e-5)
    assert (full.prompt_readout[0] - full.prompt_readout[1]).abs().max() > 1e-5  # frame-dependent
    assert model.run(emb, [], layer=0, prompt_readout=True).prompt_readout is None
    assert model.run(emb, [p_a], layer=0).prompt_readout is None  # not asked for


def test_a_method_needing_what_the_backbone_lacks_is_refused_naming_all_three(setup):
    model, _, _ = setup
    deep = Method("deep_soft_prompt", "soft_prompt", needs=frozenset({Capability.PREFIX_CACHE,
                                                                     Capability.DEEP_PROMPTS}))
    with pytest.raises(CapabilityError, match=r"method 'deep_soft_prompt' needs the backbone capability "
                                              rf"deep_prompts, which the {model.kind} backbone"):
        require(deep.name, deep.needs, model.kind, model.capabilities, model.weights_hash())
    for name in METHODS:  # every shipped prompt method runs on a Qwen-VL backbone; the weight adapter does not yet
        if Capability.WEIGHT_ADAPTER in METHODS[name].needs:
            with pytest.raises(CapabilityError, match="weight_adapter"):
                require(name, METHODS[name].needs, model.kind, model.capabilities)
        else:
            require(name, METHODS[name].needs, model.kind, model.capabilities)
    assert Capability.PREFIX_EXTENSION not in model.capabilities  # M-RoPE reads token ids: P_A is never cached
    assert {Capability.PREFIX_CACHE, Capability.CAMERA_MEANS, Capability.STATUS_ROWS} <= model.capabilities
    # its ego status is text: one status row a frame, which differs between frames whose status text differs
    data, emb = setup[1], setup[2].emb
    rows = model.status_rows(emb)
    assert rows.shape == (len(data), 1, D) and rows.dtype == torch.float32
    assert (rows[0] - rows[1]).abs().max() > 1e-6


def test_a_gated_frame_conditioned_prompt_trains_on_qwen(setup):
    model, data, inputs = setup
    settings = dataclasses.replace(FAST, gate=GateSettings(), mixture=MixtureSettings(k=2), stage2_p_a="trained")
    pset = train_method(model, inputs, settings, "clap_paper")
    assert pset.gate.feature == "stage1_suffix" and pset.mixture.feature == "camera_status"
    assert pset.prompts[0].shape == (1, FAST.m + FAST.n, D)


def test_a_users_decoder_loads_by_its_tensors_and_a_wrong_one_is_one_line(tmp_path):
    from clap.errors import ClapError
    from clap.planner.qwen_planner import check_model_dir, decoder_from_state, make_decoder
    from clap.planner.qwen_vl import LinearTrajectoryDecoder, MLPTrajectoryDecoder

    linear, mlp = make_decoder(D, 4, 0), make_decoder(D, 4, 16)
    assert isinstance(decoder_from_state(linear.state_dict(), D, 4, "f"), LinearTrajectoryDecoder)
    back = decoder_from_state(mlp.state_dict(), D, 4, "f")
    assert isinstance(back, MLPTrajectoryDecoder) and back.hidden.out_features == 16
    with pytest.raises(ClapError, match="does not fit this model's 8 query rows"):
        decoder_from_state(mlp.state_dict(), D, 8, "decoder.safetensors")
    with pytest.raises(ClapError, match="expected a trajectory decoder's tensors"):
        decoder_from_state({"w": torch.zeros(1)}, D, 4, "decoder.safetensors")
    with pytest.raises(ClapError, match="not a folder"):
        check_model_dir(tmp_path / "missing", "qwen2_5_vl")
    with pytest.raises(ClapError, match="holds no config.json"):
        check_model_dir(tmp_path, "qwen2_5_vl")


def test_camera_sizes_default_to_the_models_patch_grid_and_others_are_refused():
    from clap.errors import ClapError
    from clap.planner.qwen_settings import QwenTemplate

    assert QwenTemplate().resolved(28).cameras == CameraSizes((224, 448), (112, 224))  # Qwen2.5-VL's 14 x 2
    assert QwenTemplate().resolved(32).cameras == CameraSizes((256, 512), (128, 256))  # Qwen3-VL's 16 x 2
    with pytest.raises(ClapError, match="not a multiple of this model's 32-pixel"):
        QwenTemplate(side_hw=(112, 224)).resolved(32)
    with pytest.raises(ClapError, match="not set yet"):
        QwenTemplate().cameras


def test_a_loaded_prompt_set_moves_to_the_backbones_device_whole(setup):
    model, _, inputs = setup
    spec = METHODS["clap_gated"]
    pset = train_method(model, inputs, spec.settings(FAST), spec.recipe)
    moved = pset.to("cpu")
    assert all(torch.equal(a, b) for a, b in zip(moved.prompts, pset.prompts))
    assert moved.gate.prompt.device.type == "cpu" and moved.mixture.basis.device.type == "cpu"
    assert moved.gate.threshold == pset.gate.threshold and moved.mixture.feature == pset.mixture.feature
