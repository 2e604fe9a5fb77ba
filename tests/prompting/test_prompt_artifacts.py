import torch

from clap.catalog import Catalog
from clap.prompting.prompt_set import PromptSet, load_prompts, store_prompts


def test_prompt_sets_round_trip_through_the_catalog(tmp_path):
    cat = Catalog(tmp_path / "cat")
    pair = PromptSet("clap_paper", (torch.randn(1, 3, 8), torch.randn(1, 2, 8)), torch.randn(3, 8),
                      {"plan": [1.0, 0.5]}, 1.5)
    ref = store_prompts(cat, pair)
    assert ref.path.startswith("files/prompt_weights/") and store_prompts(cat, pair) == ref  # content-addressed
    back = load_prompts(cat, ref, "clap_paper")
    for a, b in zip(pair.prompts, back.prompts):
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(pair.d_star, back.d_star)
    soft = PromptSet("soft_prompt", (torch.randn(1, 5, 8),), None)
    back = load_prompts(cat, store_prompts(cat, soft), "soft_prompt")
    assert len(back.prompts) == 1 and back.d_star is None


def test_a_one_prompt_clap_set_keeps_its_d_star_and_its_gates_stage1_p_a(tmp_path):
    from clap.train.gate import fit_gate

    cat = Catalog(tmp_path / "cat")
    x, p_a = torch.randn(30, 8), torch.randn(1, 3, 8)
    gate = fit_gate(x, x[:, 0] > 0, "stage1_suffix", prompt=p_a, n_reserved=2, threshold=0.9)
    pair = PromptSet("clap_paper", (torch.randn(1, 5, 8),), torch.randn(3, 8), gate=gate)
    back = load_prompts(cat, store_prompts(cat, pair), "clap_paper")
    assert len(back.prompts) == 1
    torch.testing.assert_close(back.prompts[0], pair.prompts[0])
    torch.testing.assert_close(back.d_star, pair.d_star)
    torch.testing.assert_close(back.gate.prompt, p_a)
    assert back.gate.n_reserved == 2 and back.gate.threshold == 0.9
    torch.testing.assert_close(back.gate.probability(x), gate.probability(x))


def test_a_set_whose_stage2_trained_p_a_on_keeps_stage1s_p_a_without_a_gate(tmp_path):
    import dataclasses

    import numpy as np

    from clap.methods.settings import ClapSettings
    from clap.train.batching import prepare
    from clap.train.recipes import train_method
    from tests.fakes.planners import fake_data, random_planner

    model, data = random_planner(0, frozen=True), fake_data(12, seed=1)
    challenging = torch.arange(12) % 3 == 0
    inputs = prepare(model, model.inputs(data, np.arange(12)), data.future, challenging, challenging.long())
    base = ClapSettings(m=3, n=2, stage1_epochs=2, stage2_epochs=2, batch_size=6, lr=1e-2, init_scale=0.1)
    trained = train_method(model, inputs, dataclasses.replace(base, stage2_p_a="trained"), "clap_paper")
    frozen = train_method(model, inputs, base, "clap_paper")
    assert frozen.stage1_p_a is None and trained.gate is None
    torch.testing.assert_close(trained.stage1_p_a, frozen.prompts[0])  # the same stage 1 (same seed)
    assert not torch.equal(trained.prompts[0][:, :3], trained.stage1_p_a)  # stage 2 moved the prompt's copy
    cat = Catalog(tmp_path / "cat")
    back = load_prompts(cat, store_prompts(cat, trained), "clap_paper")
    torch.testing.assert_close(back.stage1_p_a, trained.stage1_p_a)
    assert load_prompts(cat, store_prompts(cat, frozen), "clap_paper").stage1_p_a is None


def test_a_prompt_set_holds_one_prompt_or_a_pair():
    import pytest

    with pytest.raises(ValueError, match="one prompt or a pair"):
        PromptSet("clap_paper", (torch.randn(1, 3, 8),) * 3, None)
