"""The reference planner as a CLAP backbone: splicing, readout gradients, masking, frozen hash, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from clap.planner.backbone import Capability
from clap.planner.data import N_HINTS, SCENE_WORDS
from clap.planner.predict import predict
from clap.planner.reference import ReferencePlanner
from clap.planner.train import TrainSettings, train, trajectory_loss
from tests.fixtures.backbone_contract import check_prompt_gradients
from tests.fakes.planners import CFG, fake_data, random_planner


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


def test_the_reference_planner_declares_every_capability_and_its_inputs(model):
    assert model.kind == "reference" and model.capabilities == frozenset(Capability)
    assert model.cameras.front_hw == CFG.front_hw and model.cameras.side_hw == CFG.side_hw
    data = fake_data(3)
    batch = model.inputs(data, np.arange(3), notice=[["stop_sign"], [], ["construction", "slow_bus"]])
    assert batch["hints"].tolist() == [[SCENE_WORDS.index("stop_sign"), 0], [0, 0],
                                       [SCENE_WORDS.index("construction"), SCENE_WORDS.index("slow_bus")]]
    assert torch.equal(model.inputs(data, [1])["front"], data.front[[1]])


def test_the_same_training_stored_again_adds_no_row_and_another_one_does(tmp_path):
    # a run killed after its planners commit is run again and trains the same weights: one row, not two
    from clap.catalog import Catalog, Lineage
    from clap.planner.artifacts import latest_planner, save_planner

    cat = Catalog(tmp_path / "cat")
    model = random_planner()
    lineage = Lineage(producer="tests", code_version="t", config_hash="c")

    def store(settings: dict) -> None:
        save_planner(cat, "reference", model.state_dict(), model.cfg.to_dict(), model.weights_hash(), 10, settings,
                     "trainval", [1.0, 0.5], 1.0, lineage)

    store({"epochs": 1})
    store({"epochs": 1})
    assert cat.read_table("planners").num_rows == 1
    store({"epochs": 2})
    assert cat.read_table("planners").num_rows == 2
    assert latest_planner(cat).backbone_hash == model.weights_hash()


def test_predictions_of_a_planner_come_back_after_another_planners_replaced_them_and_are_not_written_twice(
        tiny_world, tmp_path):
    # a split's predictions hold one planner's rows; predicting with planner A after B must bring A's back (its
    # cached run no longer describes the table), and predicting A again writes nothing
    from clap.catalog import Lineage
    from clap.planner.artifacts import save_planner
    from clap.planner.frozen import predict_split
    from tests.navsim.test_annotations import _ingest

    cat = _ingest(tiny_world, "test", tmp_path / "cat")
    lineage = Lineage(producer="tests", code_version="t", config_hash="c")
    refs = []
    for seed in (0, 1):
        m = random_planner(seed)
        refs.append(save_planner(cat, "reference", m.state_dict(), m.cfg.to_dict(), m.weights_hash(), 10,
                                 {"seed": seed}, "trainval", [1.0], 1.0, lineage))
    a, b = refs

    def holder() -> set:
        return set(cat.read_table("predictions").to_pandas().backbone_hash)

    first = predict_split(cat, a, "test", "code")
    predict_split(cat, b, "test", "code")
    assert holder() == {b.backbone_hash}
    again = predict_split(cat, a, "test", "code")
    assert holder() == {a.backbone_hash} and again > first
    assert predict_split(cat, a, "test", "code") == again  # nothing new: no commit
    assert predict_split(cat, a, "test", "other code") > again
    # the task's cache key: the same one while the split holds A's rows, none (run, never read from a cache) while
    # it holds another planner's
    from tasks.frozen import predict_key

    params = {"catalog_root": str(tmp_path / "cat"), "split": "test"}
    key_a = predict_key(None, {**params, "planner": a})
    assert key_a is not None and predict_key(None, {**params, "planner": b}) is None
    predict_split(cat, b, "test", "code")
    assert predict_key(None, {**params, "planner": a}) is None and predict_key(None, {**params, "planner": b})
