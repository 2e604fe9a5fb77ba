"""CLAP's stages on a tiny frozen planner: each stage lowers its own loss, the planner stays frozen."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from clap.evaluate.predict import predict_frames
from clap.methods.registry import PROMPT_RECIPES
from clap.methods.settings import ClapSettings, GateSettings, SettingsError
from clap.train.batching import Config, init_prompt
from clap.train.recipes import train_method
from clap.train.stage1 import directions, readouts_without_p_b
from clap.train.stage2 import Stage2Config, stage2_terms, train_stage2
from tests.fakes.planners import CFG, random_planner, roadblock

# full batches: the epoch losses then measure the objective itself, not which frames shared a batch
FAST = ClapSettings(m=4, n=4, stage1_epochs=8, stage2_epochs=12, batch_size=24, lr=1e-2, tau=0.5, init_scale=0.1)
GATED = dataclasses.replace(FAST, gate=GateSettings())


@pytest.fixture(scope="module")
def setup():
    model = random_planner(0, frozen=True)
    data, inputs = roadblock(model)
    return model, data, inputs


def _lone_prompt(settings, seed, rows=4, mask=None):
    """A stage-2 configuration training one prompt of ``rows`` rows alone in the slot (the soft prompt's)."""
    config = Config(settings, torch.Generator().manual_seed(seed))
    return Stage2Config(config, init_prompt(rows, random_planner(0, frozen=True), config), mask=mask)


@pytest.mark.parametrize("method", PROMPT_RECIPES)  # the adapter: tests/prompting/test_adapter.py
def test_each_method_trains_and_leaves_the_planner_frozen(setup, method):
    model, data, inputs = setup
    before = model.weights_hash()
    pair = train_method(model, inputs, FAST, method)
    assert model.weights_hash() == before
    # each method lowers the objective it optimises (L_dir is unbounded below, so for CLAP that is the total)
    optimised = pair.losses["plan"] if method == "soft_prompt" else pair.losses["total"]
    assert optimised[-1] < optimised[0]
    if method in ("clap_paper", "clap_paper_random_dir"):
        assert pair.d_star.shape == (FAST.k_dirs, CFG.d_model)
    assert len(pair.prompts) == (1 if method == "soft_prompt" else 2)
    traj = predict_frames(model, data.subset(range(4)), pair, FAST.layer).trajectory
    assert traj.shape == (4, 8, 3) and np.isfinite(traj).all()


def test_stage1_lowers_supcon(setup):
    model, _, inputs = setup
    pair = train_method(model, inputs, FAST, "clap_paper")
    assert pair.losses["supcon"][-1] < pair.losses["supcon"][0]


def test_directions_are_orthonormal_with_fixed_signs():
    g = torch.Generator().manual_seed(0)
    h = torch.randn(30, 6, generator=g)
    challenging = torch.zeros(30, dtype=torch.bool)
    challenging[:10] = True
    h[challenging] += torch.tensor([3.0, 0, 0, 0, 0, 0])
    d = directions(h, challenging, 3)
    torch.testing.assert_close(d @ d.T, torch.eye(3), atol=1e-5, rtol=0)
    residual = h[challenging] - h[~challenging].mean(0)
    assert ((residual @ d.T).mean(0) > 0).all()
    assert d[0, 0].abs() > 0.9  # the shift is the main direction
    with pytest.raises(ValueError):
        directions(h, torch.ones(30, dtype=torch.bool), 2)


def test_h_without_p_b_equals_masking_a_real_p_b(setup):
    model, _, inputs = setup
    p_a, p_b = torch.randn(1, FAST.m, CFG.d_model), torch.randn(1, FAST.n, CFG.d_model)
    (without,) = readouts_without_p_b(model, inputs, [p_a], [Config.of(FAST)])
    masked = model.run(inputs.emb, [p_a, p_b], layer=FAST.layer, masked_prompts=(1,)).readout
    torch.testing.assert_close(without, masked, rtol=1e-5, atol=1e-5)


def _loss_terms(setup, settings, mask=None, seed=0):
    model, _, inputs = setup
    gen = torch.Generator().manual_seed(seed)
    h = torch.randn(len(inputs), CFG.d_model, generator=gen, requires_grad=True)
    h0 = torch.randn(len(inputs), CFG.d_model, generator=gen)
    traj = torch.randn(len(inputs), 8, 3, generator=gen)
    d_star = directions(h0, inputs.challenging, 2)
    idx = torch.arange(len(inputs))
    config = Stage2Config(Config.of(settings), torch.zeros(1, 4, CFG.d_model), d_star=d_star, lambda_dir=0.1,
                          lambda_reg=0.1, mask=mask)
    terms = stage2_terms(traj, h, h0, idx, inputs, config)
    return h, (terms.total, terms.plan, terms.direction, terms.reg)


def test_a_train_mask_restricts_every_stage2_term_to_the_frames_it_marks(setup):
    _, _, inputs = setup
    ch = inputs.challenging
    everything = _loss_terms(setup, FAST, torch.ones(len(inputs), dtype=torch.bool))[1]
    unmasked = _loss_terms(setup, FAST)[1]
    for a, b in zip(everything, unmasked):
        torch.testing.assert_close(a, b)
    # drop half the challenging and half the normal frames: each term is its mean over the frames left
    mask = torch.ones(len(inputs), dtype=torch.bool)
    mask[torch.nonzero(ch)[::2, 0]] = False
    mask[torch.nonzero(~ch)[::2, 0]] = False
    h, (total, plan, direction, reg) = _loss_terms(setup, FAST, mask)
    _, _, inputs = setup
    gen = torch.Generator().manual_seed(0)
    torch.randn(len(inputs), CFG.d_model, generator=gen)
    h0 = torch.randn(len(inputs), CFG.d_model, generator=gen)
    traj = torch.randn(len(inputs), 8, 3, generator=gen)
    d_star = directions(h0, ch, 2)
    hard, normal = ch & mask, ~ch & mask
    ade = torch.linalg.norm(traj[..., :2] - inputs.future[..., :2], dim=-1).mean(-1)
    torch.testing.assert_close(plan, ade[hard].mean())
    dh = h - h0
    torch.testing.assert_close(direction, -(dh[hard] @ d_star.T).sum(1).mean())
    torch.testing.assert_close(reg, dh[normal].square().sum(1).mean())
    total.backward()
    assert h.grad[~mask].abs().max() == 0 and h.grad[mask].abs().max() > 0
    # L_plan over every frame the mask keeps, normal ones too; the feature terms are unchanged
    _, (_, plan_all, direction_all, reg_all) = _loss_terms(setup, dataclasses.replace(FAST, plan_frames="all"), mask)
    torch.testing.assert_close(plan_all, ade[mask].mean())
    torch.testing.assert_close((direction_all, reg_all), (direction, reg))


def test_the_hinged_direction_term_stops_pushing_past_its_margin(setup):
    _, _, inputs = setup
    h, (_, _, paper_dir, _) = _loss_terms(setup, FAST)
    h_hinge, (_, _, hinge, _) = _loss_terms(setup, dataclasses.replace(FAST, dir_margin=1e-3))
    h_far, (_, _, far, _) = _loss_terms(setup, dataclasses.replace(FAST, dir_margin=1e3))
    projection = -paper_dir  # the mean projection of the challenging frames' dh on d*
    torch.testing.assert_close(far, 1e3 - projection)  # far below the margin: the paper's term plus a constant
    far.backward()
    paper_dir.backward()
    torch.testing.assert_close(h_far.grad, h.grad)
    # per frame, a projection past the margin contributes neither loss nor gradient
    hinge.backward()
    gen = torch.Generator().manual_seed(0)
    torch.randn(len(inputs), CFG.d_model, generator=gen)
    h0 = torch.randn(len(inputs), CFG.d_model, generator=gen)
    per_frame = ((h_hinge - h0).detach() @ directions(h0, inputs.challenging, 2).T).sum(1)
    past, short = inputs.challenging & (per_frame > 1e-3), inputs.challenging & (per_frame < 1e-3)
    assert past.any() and short.any()
    assert h_hinge.grad[past].abs().max() == 0 and (h_hinge.grad[short].abs().sum(1) > 0).all()
    torch.testing.assert_close(hinge, (1e-3 - per_frame[inputs.challenging]).clamp_min(0).mean())


def test_stage2_on_no_frames_leaves_p_b_at_its_init_and_gated_frames_are_recorded(setup):
    model, _, inputs = setup
    none = torch.zeros(len(inputs), dtype=torch.bool)
    (p_b,), _, _ = train_stage2(model, inputs, [_lone_prompt(FAST, 3, mask=none)])
    init = init_prompt(4, model, Config(FAST, torch.Generator().manual_seed(3)))
    torch.testing.assert_close(p_b, init.detach())
    for method in ("clap_paper", "soft_prompt"):
        pair = train_method(model, inputs, GATED, method)
        accepted = pair.gate.accept(pair.gate.features(model, inputs.emb, inputs.cache))
        assert pair.losses["stage2_frames"] == [float(accepted.sum())] and 0 < accepted.sum() < len(inputs)


def test_a_gate_that_accepts_no_hard_training_frame_leaves_stage2_all_frames(setup, monkeypatch):
    from clap.prompting.gate import Gate

    model, _, inputs = setup
    monkeypatch.setattr(Gate, "probability", lambda self, features: torch.zeros(len(features)))
    pair = train_method(model, inputs, GATED, "soft_prompt")
    assert pair.losses["stage2_frames"] == [float(len(inputs))]
    assert pair.losses["plan"][-1] < pair.losses["plan"][0]  # P_B was trained, not left at its init


def test_stage2_epoch_logs_average_each_term_over_its_own_frames(setup):
    """With small batches many hold no hard (or no accepted) frame; the epoch's L_plan is still the mean over the
    accepted hard frames, not diluted by the batches without one. lr ~ 0 keeps the prompt at its init, so the
    epoch's log can be checked against one forward."""
    model, _, inputs = setup
    still = dataclasses.replace(FAST, batch_size=3, stage2_epochs=1, lr=1e-12)
    mask = torch.zeros(len(inputs), dtype=torch.bool)
    mask[:7] = True  # three hard frames (0, 3, 6) and four normal ones
    (p,), (log,), _ = train_stage2(model, inputs, [_lone_prompt(still, 5, mask=mask)])
    with torch.no_grad():
        out = model.run(inputs.emb, [p], layer=still.layer)
        frozen = model.run(inputs.emb, [], layer=still.layer)
    ade = torch.linalg.norm(out.trajectory[..., :2] - inputs.future[..., :2], dim=-1).mean(dim=-1)
    hard, normal = inputs.challenging & mask, ~inputs.challenging & mask
    assert log.plan[0] == pytest.approx(ade[hard].mean().item(), rel=1e-4)
    reg = (out.readout - frozen.readout)[normal].square().sum(dim=1).mean().item()
    assert log.reg[0] == pytest.approx(reg, rel=1e-3)
    (p,), (log,), _ = train_stage2(model, inputs, [_lone_prompt(dataclasses.replace(still, plan_frames="all"), 5,
                                                                 mask=mask)])
    assert log.plan[0] == pytest.approx(ade[mask].mean().item(), rel=1e-4)


def test_stage2_may_train_p_a_on_as_the_lead_rows_of_one_prompt(setup):
    model, _, inputs = setup
    trained = dataclasses.replace(GATED, stage2_p_a="trained")
    pair = train_method(model, inputs, trained, "clap_paper")
    (prompt,) = pair.prompts
    assert prompt.shape == (1, FAST.m + FAST.n, CFG.d_model)
    assert pair.d_star is not None and pair.gate.prompt.shape == (1, FAST.m, CFG.d_model)
    assert pair.losses["total"][-1] < pair.losses["total"][0]
    # it starts as [P_A, fresh rows]: with a vanishing step the lead rows are stage 1's P_A, which the gate keeps
    still = dataclasses.replace(trained, stage2_epochs=1, lr=1e-12)
    pair = train_method(model, inputs, still, "clap_paper")
    torch.testing.assert_close(pair.prompts[0][:, :FAST.m], pair.gate.prompt)
    with pytest.raises(ValueError, match="no P_A"):
        train_method(model, inputs, trained, "soft_prompt")


def test_settings_are_checked_with_one_line_errors():
    with pytest.raises(SettingsError):
        ClapSettings(m=0)
    with pytest.raises(SettingsError, match="dir_margin"):
        ClapSettings(dir_margin=0.0)
    with pytest.raises(SettingsError, match=r"gate.threshold must lie in \(0, 1\)"):
        GateSettings(threshold=1.0)
    with pytest.raises(SettingsError, match="plan_frames"):
        ClapSettings(plan_frames="everything")
    with pytest.raises(SettingsError, match="gate must be a GateSettings"):
        ClapSettings(gate=0.9)
