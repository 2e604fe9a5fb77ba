"""The reference planner as a CLAP backbone: splicing, readout gradients, masking, frozen hash, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from clap.planner.data import PlannerData
from clap.planner.reference import N_HINTS, SCENE_WORDS, PlannerConfig, ReferencePlanner
from clap.planner.train import TrainSettings, predict, train, trajectory_loss
from tests.backbone_checks import check_prompt_gradients

CFG = PlannerConfig(d_model=32, n_layers=2, n_heads=2, front_hw=(32, 64), side_hw=(16, 32), max_filler=4)


def fake_data(n: int = 24, seed: int = 0) -> PlannerData:
    g = torch.Generator().manual_seed(seed)
    speed = torch.rand(n, generator=g) * 10
    future = torch.zeros(n, 8, 3)
    future[..., 0] = speed[:, None] * 0.5 * torch.arange(1, 9)
    future[..., 1] = 0.2 * torch.arange(1, 9) ** 1.5  # a bend constant velocity cannot follow
    return PlannerData(
        tokens=[f"t{i}" for i in range(n)], roadblock_ids=["rb"] * n,
        front=torch.randint(0, 255, (n, 3, *CFG.front_hw), generator=g, dtype=torch.uint8),
        side=torch.randint(0, 255, (n, 3, 3, *CFG.side_hw), generator=g, dtype=torch.uint8),
        command=torch.ones(n, dtype=torch.long), ego=torch.stack([speed, *torch.zeros(3, n)], dim=1),
        history=torch.zeros(n, 4, 3), future=future,
    )


def random_planner(seed: int = 0, frozen: bool = False) -> ReferencePlanner:
    """A tiny planner with every matrix random: the zero-initialised head would hide gradient paths."""
    torch.manual_seed(seed)
    m = ReferencePlanner(CFG)
    for p in m.parameters():
        if p.dim() > 1:
            torch.nn.init.normal_(p, std=0.05)
        p.requires_grad_(not frozen)
    return m.eval()


@pytest.fixture
def model():
    return random_planner(0)


def test_inference_leaves_the_weights_hash_unchanged(model):
    before = model.weights_hash()
    predict(model, fake_data())
    model(fake_data().batch(np.arange(4)), prompts=[torch.randn(1, 5, CFG.d_model)])
    assert model.weights_hash() == before
    with torch.no_grad():
        next(model.parameters()).add_(1e-3)
    assert model.weights_hash() != before


def test_gradients_reach_a_spliced_prompt_through_the_readout_but_not_the_visual_rows(model):
    check_prompt_gradients(model, model.embed(fake_data().batch(np.arange(6))), CFG.d_model, CFG.n_layers)


def test_visual_rows_do_not_depend_on_the_prompts(model):
    batch = fake_data().batch(np.arange(3))
    a = model(batch, prompts=[torch.randn(1, 7, CFG.d_model)], layer=1).visual
    b = model(batch, prompts=[torch.randn(1, 2, CFG.d_model)], layer=1).visual
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


def test_camera_means_pool_each_cameras_patches_and_the_front_columns(model):
    data = fake_data(n=3)
    emb = model.embed(data.batch(np.arange(3)))
    got = model.camera_means(emb, front_columns=4)
    rows, cols = CFG.front_hw[0] // CFG.patch, CFG.front_hw[1] // CFG.patch  # 2 x 4 patches
    n_side = (CFG.side_hw[0] // CFG.patch) * (CFG.side_hw[1] // CFG.patch)
    front = emb.prefix[:, 1:1 + rows * cols]
    want = [front.mean(dim=1)]
    want += [emb.prefix[:, 1 + rows * cols + c * n_side:1 + rows * cols + (c + 1) * n_side].mean(dim=1)
             for c in range(3)]
    want += [front[:, [r * cols + c for r in range(rows)]].mean(dim=1) for c in range(cols)]  # one column each
    assert got.shape == (3, 8, CFG.d_model)
    torch.testing.assert_close(got, torch.stack(want, dim=1))
    torch.testing.assert_close(model.camera_means(emb), got[:, :4])
    # a change in one side camera's image moves that camera's mean only
    data.side[0, 1] = 255 - data.side[0, 1]
    moved = model.camera_means(model.embed(data.batch(np.arange(3))), front_columns=4)
    changed = (moved[0] - got[0]).abs().amax(dim=1) > 1e-6
    assert changed.tolist() == [False, False, True, False, False, False, False, False]


def test_masking_a_prompt_equals_dropping_it_with_the_same_positions(model):
    batch = fake_data().batch(np.arange(4))
    emb = model.embed(batch)
    p_a, p_b = torch.randn(1, 4, CFG.d_model), torch.randn(1, 6, CFG.d_model)
    masked = model.run(emb, [p_a, p_b], layer=0, masked_prompts=(1,))
    dropped = model.run(emb, [p_a, p_b], layer=0, dropped_prompts=(1,))
    torch.testing.assert_close(masked.readout, dropped.readout, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(masked.trajectory, dropped.trajectory, rtol=1e-5, atol=1e-5)
    full = model.run(emb, [p_a, p_b], layer=0)
    assert not torch.allclose(full.readout, masked.readout)
    # dropping keeps positions: it differs from simply omitting the prompt (which shifts the suffix)
    omitted = model.run(emb, [p_a], layer=0)
    assert not torch.allclose(omitted.readout, dropped.readout)


def test_prefix_is_embedded_once_and_prompts_broadcast(model):
    batch = fake_data().batch(np.arange(5))
    emb = model.embed(batch)
    assert emb.prefix.shape == (5, 1 + CFG.n_visual, CFG.d_model)
    assert emb.suffix.shape == (5, 6 + N_HINTS + CFG.n_queries, CFG.d_model)
    shared = torch.randn(1, 3, CFG.d_model)
    a = model.run(emb, [shared]).trajectory
    b = model.run(emb, [shared.expand(5, -1, -1)]).trajectory
    torch.testing.assert_close(a, b)


def test_a_notice_sets_hint_tokens(model):
    batch = fake_data().batch(np.arange(2))
    noticed = model.notice(batch, ["construction"])
    assert noticed["hints"][:, 0].tolist() == [SCENE_WORDS.index("construction")] * 2
    assert not torch.equal(model(batch).trajectory, model(noticed).trajectory)


def test_training_is_deterministic_and_lowers_the_loss():
    data = fake_data(32)
    hashes, losses = [], []
    for _ in range(2):
        torch.manual_seed(0)
        m = ReferencePlanner(CFG)
        losses.append(train(m, data, TrainSettings(epochs=4, batch_size=8, seed=3), show_progress=False))
        hashes.append(m.weights_hash())
    assert hashes[0] == hashes[1] and losses[0] == losses[1]
    assert losses[0][-1] < losses[0][0]


def test_trajectory_loss_by_hand():
    gt = torch.zeros(1, 8, 3)
    pred = torch.zeros(1, 8, 3)
    pred[..., 0] = 3.0
    pred[..., 1] = 4.0
    pred[..., 2] = 0.2
    assert trajectory_loss(pred, gt, heading_weight=0.5).item() == pytest.approx(5.0 + 0.1)
