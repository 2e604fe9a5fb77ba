"""The research code: every script imports against the product's API, the research settings with their knobs off
train exactly as the product does, and each knob the rounds tried still does what research/journal.md says it did."""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path

import numpy as np
import pytest
import torch

from clap.methods.registry import METHODS
from clap.methods.settings import GateSettings, MixtureSettings, SettingsError
from clap.prompting.features import read_feature
from clap.train.recipes import train_method
from research.engine import ResearchSettings, from_flat, train_p_a, train_variant
from tests.fakes.planners import CFG, random_planner, roadblock

RESEARCH = sorted(p.stem for p in (Path(__file__).resolve().parents[2] / "research").glob("*.py"))
FAST = ResearchSettings(m=4, n=4, stage1_epochs=8, stage2_epochs=12, batch_size=24, lr=1e-2, tau=0.5, init_scale=0.1)
GATED = dataclasses.replace(FAST, gate=GateSettings())


@pytest.fixture(scope="module")
def setup():
    model = random_planner(0, frozen=True)
    _, inputs = roadblock(model)
    return model, inputs


@pytest.mark.parametrize("name", RESEARCH)
def test_every_research_module_imports_with_package_imports_only(name):
    module = importlib.import_module(f"research.{name}")
    source = Path(module.__file__).read_text()
    assert "sys.path" not in source, f"research/{name}.py edits sys.path"


@pytest.mark.parametrize("method", ["clap", "clap_gated", "soft_prompt_gated", "clap_paper_random_dir"])
def test_research_settings_with_their_knobs_off_train_as_the_product_does(setup, method):
    model, inputs = setup
    spec = METHODS[method]
    product = train_method(model, inputs, spec.settings(dataclasses.replace(FAST, stage2_epochs=3)), spec.recipe)
    research = train_variant(model, inputs, spec.settings(dataclasses.replace(FAST, stage2_epochs=3)), spec.recipe)
    for a, b in zip(product.prompts, research.prompts):
        assert torch.equal(a, b)
    assert product.losses == research.losses


def test_the_flat_vocabulary_of_the_rounds_reads_as_nested_settings():
    s = from_flat({"apply_rule": "gate", "gate_threshold": 0.9, "prompt_mixture": 4, "lr": 1e-2})
    assert s.gate == GateSettings(threshold=0.9) and s.stage2_frames == "all"  # a late gate, as it was then
    assert s.mixture == MixtureSettings(k=4) and s.mixture_feature == "visual" and s.lr == 1e-2
    assert from_flat({"apply_rule": "gate", "stage2_frames": "gate_accepted"}).stage2_frames == "gate_accepted"
    with pytest.raises(SettingsError, match="need apply_rule"):
        from_flat({"gate_threshold": 0.9})
    with pytest.raises(SettingsError, match="stage2_threshold"):
        ResearchSettings(stage2_threshold=0.5)
    with pytest.raises(SettingsError, match="input prompts"):
        ResearchSettings(deep_prompt=True, stage2_p_a="trained")


def test_stage2_threshold_picks_stage2_frames_but_not_the_deployed_gate(setup):
    model, inputs = setup
    strict = dataclasses.replace(FAST, gate=GateSettings(threshold=0.9))
    wide = dataclasses.replace(strict, stage2_threshold=0.2)
    for method in ("clap_paper", "soft_prompt"):
        a, b = train_variant(model, inputs, strict, method), train_variant(model, inputs, wide, method)
        p = b.gate.probability(b.gate.features(model, inputs.emb, inputs.cache))
        torch.testing.assert_close(a.gate.weight, b.gate.weight)  # the same gate, deployed at 0.9
        assert b.gate.threshold == 0.9
        assert a.losses["stage2_frames"] == [float((p > 0.9).sum())]
        assert b.losses["stage2_frames"] == [float((p > 0.2).sum())] and (p > 0.2).sum() > (p > 0.9).sum()


def test_stage2_on_the_accepted_hard_frames_keeps_every_normal_frame(setup):
    model, inputs = setup
    accepted = dataclasses.replace(FAST, gate=GateSettings(threshold=0.9))
    hard_only = dataclasses.replace(accepted, stage2_frames="gate_accepted_hard")
    a, b = train_variant(model, inputs, accepted, "clap_paper"), train_variant(model, inputs, hard_only, "clap_paper")
    on = b.gate.accept(b.gate.features(model, inputs.emb, inputs.cache))
    assert a.losses["stage2_frames"] == [float(on.sum())]
    assert b.losses["stage2_frames"] == [float((on & inputs.challenging).sum() + (~inputs.challenging).sum())]
    assert min(b.losses["reg"]) > 0  # L_reg acts on the normal frames


def test_stage1_keep_holds_the_trajectories_with_p_a_alone_near_the_frozen_planners(setup):
    model, inputs = setup
    plain = dataclasses.replace(FAST, stage1_epochs=20, lr=3e-2, init_scale=1.0)

    def drift(settings):
        p_a, _ = train_p_a(model, inputs, settings, seed=1)
        with torch.no_grad():
            alone = model.run(inputs.emb, [p_a, torch.zeros(1, settings.n, CFG.d_model)], dropped_prompts=(1,))
            frozen = model.run(inputs.emb, [])
        return torch.linalg.norm(alone.trajectory[..., :2] - frozen.trajectory[..., :2], dim=-1).mean().item()

    assert drift(dataclasses.replace(plain, stage1_keep=3.0)) < 0.5 * drift(plain)


def test_a_late_gate_is_fitted_after_stage2_on_stage1s_p_a(setup):
    model, inputs = setup
    late = dataclasses.replace(GATED, stage2_frames="all", stage2_p_a="trained")
    pset = train_variant(model, inputs, late, "clap_paper")
    assert "stage2_frames" not in pset.losses  # stage 2 saw every frame
    torch.testing.assert_close(pset.gate.prompt, pset.stage1_p_a)
    assert not torch.allclose(pset.prompts[0][:, :FAST.m], pset.stage1_p_a)  # the lead rows moved on in stage 2


def test_the_gate_may_read_the_frozen_visual_rows_or_p_as_own_rows(setup):
    model, inputs = setup
    visual = train_variant(model, inputs, dataclasses.replace(GATED, gate_feature="visual"), "soft_prompt")
    assert visual.gate.feature == "visual" and visual.gate.prompt is None
    rows = train_variant(model, inputs, dataclasses.replace(GATED, stage1_readout="prompt_rows"), "clap_paper")
    assert rows.gate.feature == "stage1_prompt_rows"
    torch.testing.assert_close(rows.gate.prompt, rows.prompts[0])


@pytest.mark.parametrize("method", ["clap_paper", "soft_prompt"])
def test_stage_2_trains_a_deep_p_b_and_leaves_the_planner_frozen(setup, method):
    model, inputs = setup
    before = model.weights_hash()
    pset = train_variant(model, inputs, dataclasses.replace(FAST, stage2_epochs=3, deep_prompt=True), method)
    assert model.weights_hash() == before
    rows = FAST.n if method == "clap_paper" else FAST.m + FAST.n
    assert pset.prompts[-1].shape == (1, model.n_layers, rows, model.d_model)
    if method == "clap_paper":
        assert pset.prompts[0].dim() == 3  # P_A stays an input prompt: stage 1 reads block `layer`


@pytest.mark.parametrize("feature,block", [("visual", None), ("readout", 1), ("visual_readout", None),
                                           ("cameras", 1), ("stage1", None)])
def test_the_mixture_features_the_rounds_tried_are_read_as_stored(setup, feature, block):
    model, inputs = setup
    s = dataclasses.replace(FAST, stage2_epochs=2, mixture=MixtureSettings(k=2), mixture_feature=feature,
                            mixture_layer=block, stage2_p_a="trained")
    pset = train_variant(model, inputs, s, "clap_paper")
    layer = FAST.layer if block is None else block
    assert pset.mixture.layer == layer
    want = "stage1_suffix" if feature == "stage1" else feature
    assert pset.mixture.feature == want
    feats = read_feature(model, inputs.emb, inputs.cache, want, layer, pset.mixture.prompt, pset.mixture.n_reserved)
    torch.testing.assert_close(pset.mixture.mean, feats.mean(dim=0))


def test_the_l2_penalty_holds_the_mixture_weights_back(setup):
    model, inputs = setup
    s = dataclasses.replace(FAST, stage2_epochs=20, lr=1e-1, mixture=MixtureSettings(k=4))
    free = train_variant(model, inputs, s, "soft_prompt").mixture.weight.norm()
    held = train_variant(model, inputs, dataclasses.replace(s, mixture_l2=10.0), "soft_prompt").mixture.weight
    assert held.norm() < 0.5 * free


def test_normal_consistency_keeps_the_normal_frames_trajectories(setup):
    model, inputs = setup
    s = dataclasses.replace(FAST, stage2_epochs=20, lr=5e-2, plan_frames="challenging")
    kept = dataclasses.replace(s, extra_loss="normal_consistency", extra_weight=5.0)
    with torch.no_grad():
        frozen = model.run(inputs.emb, []).trajectory

    def drift(settings):
        pset = train_variant(model, inputs, settings, "soft_prompt")
        with torch.no_grad():
            traj = model.run(inputs.emb, list(pset.prompts)).trajectory
        normal = ~inputs.challenging
        return torch.linalg.norm(traj[normal, :, :2] - frozen[normal, :, :2], dim=-1).mean().item()

    assert drift(kept) < drift(s)


def test_token_norm_rows_are_as_long_as_the_planners_own_input_rows(setup):
    model, inputs = setup
    from research.engine import initial_p_a

    p_a = initial_p_a(model, inputs, dataclasses.replace(FAST, init="token_norm", init_scale=1.0))
    np.testing.assert_allclose(p_a.norm(dim=-1).numpy(), inputs.emb.suffix.norm(dim=-1).mean().item(), rtol=1e-5)


def test_the_diagnosis_splits_an_error_along_and_across_the_experts_path():
    from research.diagnose_worlds import path_errors

    t = np.arange(1, 9, dtype=float)
    heading = np.full(8, np.pi / 2)  # the expert drives along +y
    gt = np.stack([np.zeros(8), 2 * t, heading], axis=-1)[None]
    ahead = gt.copy()
    ahead[..., 1] += 1.0  # 1 m further along the path at every pose
    side = gt.copy()
    side[..., 0] -= 0.5  # 0.5 m to the expert's left (-x when driving +y)
    e = path_errors(ahead, gt)
    assert e["along"][0] == pytest.approx(1.0) and e["abs_cross"][0] == pytest.approx(0.0, abs=1e-12)
    e = path_errors(side, gt)
    assert e["abs_along"][0] == pytest.approx(0.0, abs=1e-12) and e["abs_cross"][0] == pytest.approx(0.5)
    faster = gt.copy()
    faster[:, -1, 1] += 0.5  # the last step 0.5 m longer: 1 m/s faster over its 0.5 s
    assert path_errors(faster, gt)["speed_err"][0] == pytest.approx(1.0)


def test_a_multiworld_round_reports_each_worlds_ratio_to_its_own_frozen_planner(tmp_path):
    from clap.evaluate.subsets import SubsetRow
    from research.multiworld import load_rows, ratios, save_rows

    class Result:
        def __init__(self, *rows):
            self.rows = rows

    def job(ade_hard, ade_normal, rb="rb"):
        return Result(SubsetRow(rb, "hard", ade_hard, 0.0, 10), SubsetRow(rb, "normal", ade_normal, 0.0, 5)), 1.0

    outputs = {(1, "frozen", "rb", 0): job(4.0, 1.0), (1, "m", "rb", 0): job(3.0, 1.2), (1, "m", "rb", 1): job(2.0, 0.8),
               (2, "frozen", "rb", 0): job(2.0, 1.0), (2, "m", "rb", 0): job(2.0, 2.0), (2, "m", "rb", 1): job(2.0, 2.0)}
    hard = ratios(outputs, {1: ["rb"], 2: ["rb"]}, "m", [0, 1], ("hard",))
    assert hard == {1: pytest.approx(2.5 / 4.0), 2: pytest.approx(1.0)}
    assert ratios(outputs, {1: ["rb"], 2: ["rb"]}, "m", [0, 1], ("normal",))[2] == pytest.approx(2.0)

    class Saved(Result):
        n_train_frames = 7

    save_rows(tmp_path / "round.jsonl", {k: (Saved(*r.rows), sec) for k, (r, sec) in outputs.items()})
    back = load_rows(tmp_path / "round.jsonl", ["frozen", "m"])  # an earlier round read back, beside a new one
    assert back.keys() == outputs.keys()
    assert ratios(back, {1: ["rb"], 2: ["rb"]}, "m", [0, 1], ("hard",)) == hard


def test_the_adapter_can_be_held_to_the_frozen_trajectory_on_normal_frames(setup):
    from research.validation_methods import variant_settings

    model, inputs = setup
    base = dataclasses.replace(variant_settings("lora"), stage1_epochs=3, stage2_epochs=9, lr=1e-2)
    plain = train_variant(model, inputs, base, "low_rank_adapter")
    assert plain.adapter is not None
    torch.testing.assert_close(plain.adapter.up[0][0],  # the knob off: the product's adapter
                               train_method(model, inputs, base, "low_rank_adapter").adapter.up[0][0], rtol=0, atol=0)
    kept = train_variant(model, inputs, dataclasses.replace(base, extra_loss="normal_consistency", extra_weight=10.0),
                         "low_rank_adapter")
    emb, normal = inputs.emb, ~inputs.challenging
    frozen = model.run(emb, [], cache=inputs.cache).trajectory[normal]

    def drift(pset):
        a = pset.adapter
        return (model.run(emb, [], cache=model.cache_prefix(emb, adapter=a), adapter=a).trajectory[normal]
                - frozen).norm(dim=-1).mean()
    assert drift(kept) < 0.5 * drift(plain)


def test_a_teacher_fits_its_training_frames_and_becomes_the_prompts_target(setup):
    from research.engine import _with_targets, teacher_targets
    from clap.train.batching import frozen_outputs, trajectory_ade

    model, inputs = setup
    before = model.weights_hash()
    frozen = frozen_outputs(model, inputs, FAST.layer).trajectory
    teacher = teacher_targets(model, inputs, epochs=30, seed=0)
    assert model.weights_hash() == before  # the teacher is a copy: the frozen planner stays frozen
    assert trajectory_ade(teacher, inputs.future).mean() < 0.5 * trajectory_ade(frozen, inputs.future).mean()
    s = dataclasses.replace(FAST, plan_target="mean", teacher_epochs=30)
    mean = _with_targets(model, inputs, s).future
    assert torch.allclose(mean, (teacher + inputs.future) / 2, atol=1e-5)
    assert _with_targets(model, inputs, FAST) is inputs
    with pytest.raises(SettingsError, match="share plan_target"):
        from research.engine import train_variants
        train_variants(model, inputs, [FAST, s], "soft_prompt")


def test_the_ego_history_feature_adds_the_suffixs_ego_and_history_rows_to_the_camera_columns(setup):
    model, inputs = setup
    cols = read_feature(model, inputs.emb, inputs.cache, "camera_columns", FAST.layer)
    ego = read_feature(model, inputs.emb, inputs.cache, "camera_columns_ego", FAST.layer)
    assert ego.shape == (cols.shape[0], cols.shape[1] + 5 * model.d_model)
    assert torch.equal(ego[:, :cols.shape[1]], cols)
    # the added columns are the embedded ego-status row and the four history rows, as the planner reads them
    assert torch.equal(ego[:, cols.shape[1]:], inputs.emb.suffix[:, 1:6].float().flatten(1))
