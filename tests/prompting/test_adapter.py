"""The low-rank adapter method: applied on the fly with the frozen weights untouched, trained on L_plan alone,
stored and applied like a prompt set, and refused where a backbone cannot apply it."""

import dataclasses

import numpy as np
import pytest
import torch

from clap.catalog import Catalog
from clap.evaluate.predict import predict_frames
from clap.methods.registry import METHODS
from clap.methods.settings import AdapterSettings, ClapSettings, GateSettings, MixtureSettings, SettingsError
from clap.planner.backbone import Capability, CapabilityError, require
from clap.prompting.adapter import LowRankAdapter
from clap.prompting.prompt_set import PromptSet, load_prompts, store_prompts
from clap.train.adapter import init_adapter
from clap.train.recipes import train_method
from tests.fakes.planners import random_planner, roadblock

FAST = ClapSettings(stage1_epochs=3, stage2_epochs=9)


def random_adapter(model, rank=2, seed=0, scale=1.0) -> LowRankAdapter:
    g = torch.Generator().manual_seed(seed)
    down, up = init_adapter(model, rank, g)
    up = [[torch.randn(u.shape, generator=g) * 0.1 for u in block] for block in up]
    return LowRankAdapter(tuple(tuple(t.detach() for t in d) for d in down), tuple(tuple(u) for u in up), scale)


def test_a_zero_update_is_the_frozen_planner_and_an_update_changes_prefix_and_suffix():
    model = random_planner(frozen=True)
    data, inputs = roadblock(model, n=6)
    emb = inputs.emb
    frozen = model.run(emb, [], cache=model.cache_prefix(emb)).trajectory
    g = torch.Generator().manual_seed(0)
    down, up = init_adapter(model, 3, g)  # U = 0: starts at the frozen planner
    zero = LowRankAdapter(tuple(tuple(d) for d in down), tuple(tuple(u) for u in up))
    torch.testing.assert_close(model.run(emb, [], cache=model.cache_prefix(emb, adapter=zero), adapter=zero)
                               .trajectory, frozen, rtol=0, atol=1e-6)
    adapter = random_adapter(model)
    cached = model.run(emb, [], cache=model.cache_prefix(emb, adapter=adapter), adapter=adapter)
    full = model.run(emb, [], adapter=adapter)  # no cache: one pass over prefix and suffix
    torch.testing.assert_close(cached.trajectory, full.trajectory, rtol=1e-5, atol=1e-5)
    assert (cached.trajectory - frozen).abs().max() > 1e-3
    # the update reaches the prefix rows: a cache from the frozen planner gives another trajectory
    stale = model.run(emb, [], cache=model.cache_prefix(emb), adapter=adapter).trajectory
    assert (stale - cached.trajectory).abs().max() > 1e-4
    with pytest.raises(ValueError, match="updates 1 blocks; this planner has 2"):
        model.run(emb, [], adapter=dataclasses.replace(adapter, down=adapter.down[:1], up=adapter.up[:1]))


def test_training_moves_only_the_adapter_and_fits_its_frames():
    model = random_planner(frozen=True)
    before = model.weights_hash()
    data, inputs = roadblock(model)
    settings = dataclasses.replace(METHODS["lora"].settings(FAST), lr=1e-2)
    pset = train_method(model, inputs, settings, "low_rank_adapter")
    assert model.weights_hash() == before and all(p.grad is None for p in model.parameters())
    assert pset.prompts == () and pset.adapter is not None and pset.adapter.rank == 4
    assert len(pset.losses["plan"]) == 12 and pset.losses["plan"][-1] < 0.8 * pset.losses["plan"][0]
    # on its training targets it is better than the frozen planner
    data = dataclasses.replace(data, future=inputs.future)
    assert predict_frames(model, data, pset, 0).ade.mean() < 0.8 * predict_frames(model, data, None, 0).ade.mean()
    # the same seed trains the same adapter; another seed another one
    again = train_method(model, inputs, settings, "low_rank_adapter")
    torch.testing.assert_close(again.adapter.up[0][0], pset.adapter.up[0][0], rtol=0, atol=0)
    other = train_method(model, inputs, dataclasses.replace(settings, seed=1), "low_rank_adapter")
    assert not torch.equal(other.adapter.down[0][0], pset.adapter.down[0][0])


def test_an_adapter_round_trips_through_the_catalog_and_predicts_the_same(tmp_path):
    model = random_planner(frozen=True)
    data, _ = roadblock(model, n=9)
    pset = PromptSet("lora", (), None, {"plan": [1.0]}, adapter=random_adapter(model, scale=0.5))
    cat = Catalog(tmp_path / "cat")
    back = load_prompts(cat, store_prompts(cat, pset), "lora")
    assert back.prompts == () and back.adapter.scale == 0.5 and back.gate is None and back.mixture is None
    for a, b in zip(pset.adapter.tensors().values(), back.adapter.tensors().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    np.testing.assert_array_equal(predict_frames(model, data, back, 0).trajectory,
                                  predict_frames(model, data, pset, 0).trajectory)


def test_adapter_settings_and_refusals():
    model = random_planner(frozen=True)
    assert "adapter" in {f.name for f in dataclasses.fields(ClapSettings)}
    lora = dataclasses.replace(METHODS["lora"].settings(ClapSettings()), adapter=AdapterSettings(rank=2))
    assert lora.adapter == AdapterSettings(rank=2)
    with pytest.raises(SettingsError, match="adapter.rank must be >= 1"):
        AdapterSettings(rank=0)
    with pytest.raises(SettingsError, match="takes no mixture"):
        ClapSettings(adapter=AdapterSettings(), mixture=MixtureSettings())
    with pytest.raises(SettingsError, match="needs settings.adapter"):
        train_method(model, roadblock(model, n=6)[1], FAST, "low_rank_adapter")
    with pytest.raises(SettingsError, match="applies to the low_rank_adapter recipe"):
        train_method(model, roadblock(model, n=6)[1], METHODS["lora"].settings(FAST), "soft_prompt")
    with pytest.raises(ValueError, match="holds no prompts and no mixture"):
        PromptSet("lora", (torch.zeros(1, 2, 32),), None, adapter=random_adapter(model))
    # a backbone that cannot apply an adapter is refused before any training, naming what it lacks
    assert Capability.WEIGHT_ADAPTER in METHODS["lora"].needs
    from clap.planner.qwen_vl import QwenVLBackbone

    with pytest.raises(CapabilityError, match="'lora' needs the backbone capability weight_adapter"):
        require("lora", METHODS["lora"].needs, "qwen2_5_vl", QwenVLBackbone.capabilities)


def test_a_gated_adapter_trains_on_the_frames_its_gate_accepts_and_leaves_the_others_frozen(tmp_path):
    model = random_planner(frozen=True)
    data, inputs = roadblock(model)
    settings = dataclasses.replace(METHODS["lora"].settings(FAST), lr=1e-2, m=4, n=4, gate=GateSettings(0.5))
    pset = train_method(model, inputs, settings, "low_rank_adapter")
    assert pset.gate is not None and pset.adapter is not None
    assert 0 < pset.losses["stage2_frames"][0] <= len(inputs)
    cat = Catalog(tmp_path / "cat")
    back = load_prompts(cat, store_prompts(cat, pset), "lora")
    assert back.gate is not None and back.adapter is not None
    pred, frozen = predict_frames(model, data, back, 0), predict_frames(model, data, None, 0)
    rejected = ~pred.applied
    assert pred.applied.any() and rejected.any()
    np.testing.assert_array_equal(pred.trajectory[rejected], frozen.trajectory[rejected])
    assert np.abs(pred.trajectory[pred.applied] - frozen.trajectory[pred.applied]).max() > 1e-4
