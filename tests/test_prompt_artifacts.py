import torch

from clap.catalog import Catalog, Lineage
from clap.train.artifacts import load_prompts, save_prompts
from clap.train.methods import PromptPair
from clap.train.settings import ClapSettings


def test_prompt_pairs_round_trip_through_the_catalog(tmp_path):
    cat = Catalog(tmp_path / "cat")
    pair = PromptPair("clap_paper", (torch.randn(1, 3, 8), torch.randn(1, 2, 8)), torch.randn(3, 8),
                      {"plan": [1.0, 0.5]}, 1.5)
    ref = save_prompts(cat, "rb-1", pair, ClapSettings(m=3, n=2), "abc", 4, Lineage("tests", "v", "c"))
    back = load_prompts(cat, ref, "clap_paper")
    for a, b in zip(pair.prompts, back.prompts):
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(pair.d_star, back.d_star)
    row = cat.read_table("prompts").to_pylist()[0]
    assert (row["roadblock_id"], row["m"], row["n"], row["path"]) == ("rb-1", 3, 2, ref.path)
    soft = PromptPair("soft_prompt", (torch.randn(1, 5, 8),), None)
    assert len(load_prompts(cat, save_prompts(cat, "rb-1", soft, ClapSettings(), "abc", 4,
                                              Lineage("tests", "v", "c")), "soft_prompt").prompts) == 1
