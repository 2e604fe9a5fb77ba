"""The Qwen-VL adapter as a CLAP backbone, on tiny random Qwen2.5-VL and Qwen3-VL models built from configs.

Each property the reference planner is tested for (tests/planner/test_planner.py, tests/planner/test_prefix_cache.py) is checked
here too, plus one the reference cannot have: splicing the embeddings of real tokens reproduces the model's own
forward on those tokens (its image scatter, M-RoPE positions and, for Qwen3-VL, DeepStack).
"""

from __future__ import annotations

import pytest
import torch
from tokenizers import Tokenizer, models, normalizers, pre_tokenizers
from transformers import PreTrainedTokenizerFast

from clap.planner.backbone import Embedded
from clap.planner.qwen_vl import LinearTrajectoryDecoder, PromptTokens, QwenVLBackbone, QwenVLEmbedded
from tests.fixtures.backbone_contract import check_cached_equals_full, check_prompt_gradients
from tests.fakes.planners import LAYERS, QWEN_IDS, D, tiny_vlm

IMAGE, VIDEO = QWEN_IDS["image_token_id"], QWEN_IDS["video_token_id"]
VISION_START, VISION_END = QWEN_IDS["vision_start_token_id"], QWEN_IDS["vision_end_token_id"]
TOKENS = PromptTokens(slot=270, query=271)
N_QUERIES = 3
GRIDS = ((1, 4, 6), (1, 4, 4))  # two cameras of different sizes: 6 and 4 image tokens after the 2x2 merge
PATCH_DIM = 3 * 2 * 4 * 4  # channels * temporal patch * patch * patch
WORDS = ["[UNK]", "notice", ":", ".", "construction", "stop", "sign", "slow", "bus"]
VOCAB_WORDS = {w: 20 + i for i, w in enumerate(WORDS)}


def word_tokenizer() -> PreTrainedTokenizerFast:
    tok = Tokenizer(models.WordLevel(vocab=VOCAB_WORDS, unk_token="[UNK]"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    return PreTrainedTokenizerFast(tokenizer_object=tok, unk_token="[UNK]")


def encode(text: str) -> list[int]:
    return word_tokenizer().encode(text, add_special_tokens=False)


def template(command: int, speed_digits: list[int], instruction: list[int] = ()) -> list[int]:
    """[system][vision_start image* vision_end per camera] SLOT [command, ego digits, instruction] QUERY*n."""
    ids = [3, 4, 5]
    for t, h, w in GRIDS:
        ids += [VISION_START] + [IMAGE] * (t * h * w // 4) + [VISION_END]
    return ids + [TOKENS.slot, 10 + command, *[60 + d for d in speed_digits], *instruction] + [TOKENS.query] * N_QUERIES


def fake_batch(n: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    speeds = torch.randint(0, 10, (n, 2), generator=g)
    ids = torch.tensor([template(i % 3, speeds[i].tolist()) for i in range(n)])
    grid = torch.tensor(GRIDS * n)
    pixels = torch.randn(int(grid.prod(-1).sum()), PATCH_DIM, generator=g)
    ego = torch.stack([speeds[:, 0].float(), *torch.zeros(3, n)], dim=1)
    return {"input_ids": ids, "pixel_values": pixels, "image_grid_thw": grid, "ego": ego}


def backbone(family: str, seed: int = 0) -> QwenVLBackbone:
    torch.manual_seed(seed + 100)
    return QwenVLBackbone(tiny_vlm(family, seed), LinearTrajectoryDecoder(D, N_QUERIES), TOKENS, tokenizer=encode)


@pytest.fixture(params=["qwen2_5_vl", "qwen3_vl"])
def model(request) -> QwenVLBackbone:
    return backbone(request.param)


def test_spliced_token_embeddings_reproduce_the_models_own_forward(model):
    """Prompts that are the embeddings of real tokens give what the model computes on those tokens itself."""
    batch = fake_batch()
    words_a, words_b = [7, 8, 9], [11, 12]
    embed_tokens = model.language_model.embed_tokens
    prompts = [embed_tokens(torch.tensor([words_a])), embed_tokens(torch.tensor([words_b]))]
    ids = batch["input_ids"]
    slot = int((ids[0] == TOKENS.slot).nonzero())
    spliced = torch.tensor([words_a + words_b]).expand(len(ids), -1)
    native_ids = torch.cat([ids[:, :slot], spliced, ids[:, slot + 1:]], dim=1)
    native = model.vlm(input_ids=native_ids, pixel_values=batch["pixel_values"], image_grid_thw=batch["image_grid_thw"],
                       mm_token_type_ids=(native_ids == IMAGE).int(), output_hidden_states=True)
    model.vlm.rope_deltas = None  # the model's forward keeps this state for generation; we never rely on it
    n_suffix = ids.shape[1] - slot - 1
    emb = model.embed(batch)
    for layer in range(LAYERS - 1):  # the last entry of HF's hidden_states is the final-normed one
        out = model.run(emb, prompts, layer=layer)
        expected = native.hidden_states[layer + 1][:, -n_suffix:].float().mean(dim=1)
        torch.testing.assert_close(out.readout, expected, rtol=1e-5, atol=1e-5)
    expected_traj = model.decoder(native.last_hidden_state[:, -N_QUERIES:]) + emb.base
    torch.testing.assert_close(model.run(emb, prompts).trajectory, expected_traj, rtol=1e-5, atol=1e-5)


def test_gradients_reach_a_spliced_prompt_through_the_readout_but_not_the_visual_rows(model):
    check_prompt_gradients(model, model.embed(fake_batch()), D, LAYERS)
    assert not any(p.requires_grad for p in model.parameters())  # the backbone itself is frozen


def test_visual_rows_do_not_depend_on_the_prompts(model):
    emb = model.embed(fake_batch())
    cache = model.cache_prefix(emb)
    for layer in range(LAYERS):
        a = model.run(emb, [torch.randn(1, 7, D)], layer=layer).visual
        b = model.run(emb, [torch.randn(1, 2, D)], layer=layer).visual
        c = model.run(emb, None, layer=layer).visual
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
        torch.testing.assert_close(a, c, rtol=0, atol=1e-6)
        torch.testing.assert_close(cache.visual[layer], a, rtol=1e-5, atol=1e-5)


def test_masking_a_prompt_equals_dropping_it_with_the_same_positions(model):
    emb = model.embed(fake_batch(4))
    p_a, p_b = torch.randn(1, 4, D), torch.randn(1, 6, D)
    for layer in range(LAYERS):
        masked = model.run(emb, [p_a, p_b], layer=layer, masked_prompts=(1,))
        dropped = model.run(emb, [p_a, p_b], layer=layer, dropped_prompts=(1,))
        torch.testing.assert_close(masked.readout, dropped.readout, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(masked.trajectory, dropped.trajectory, rtol=1e-5, atol=1e-5)
        full = model.run(emb, [p_a, p_b], layer=layer)
        assert not torch.allclose(full.readout, masked.readout, atol=1e-4)
        # dropping keeps positions: it differs from leaving the prompt out (which moves the suffix up)
        omitted = model.run(emb, [p_a], layer=layer)
        assert not torch.allclose(omitted.readout, dropped.readout, atol=1e-4)
    # masking the first prompt also works (its columns sit between the prefix and the second prompt)
    torch.testing.assert_close(model.run(emb, [p_a, p_b], masked_prompts=(0,)).readout,
                               model.run(emb, [p_a, p_b], dropped_prompts=(0,)).readout, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("masked, dropped", [((), ()), ((1,), ()), ((), (1,)), ((0,), ())])
def test_cached_equals_uncached_outputs_and_gradients(model, masked, dropped):
    emb = model.embed(fake_batch(3, seed=1))
    cache = model.cache_prefix(emb)
    check_cached_equals_full(model, emb, cache, D, LAYERS, masked, dropped)
    # the cached keys/values are never written: a second use gives the same answer
    prompt = torch.randn(1, 2, D)
    torch.testing.assert_close(model.run(emb, [prompt], cache=cache).readout,
                               model.run(emb, [prompt], cache=cache).readout, rtol=0, atol=0)


def test_a_cache_and_an_embedding_can_be_sliced_to_a_sub_batch(model):
    batch = fake_batch(5)
    emb = model.embed(batch)
    cache = model.cache_prefix(emb)
    idx = torch.tensor([4, 1])
    prompt = torch.randn(1, 2, D)
    a = model.run(emb.select(idx), [prompt], cache=cache.select(idx))
    b = model.run(emb, [prompt])
    torch.testing.assert_close(a.trajectory, b.trajectory[idx], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(a.readout, b.readout[idx], rtol=1e-5, atol=1e-5)


def test_prompt_training_leaves_the_weights_hash_unchanged(model):
    before = model.weights_hash()
    emb = model.embed(fake_batch())
    cache = model.cache_prefix(emb)
    prompt = torch.nn.Parameter(torch.randn(1, 4, D))
    start = prompt.detach().clone()
    opt = torch.optim.Adam([prompt], lr=1e-2)
    for step in range(3):
        out = model.run(emb, [prompt], cache=cache if step % 2 else None)
        loss = out.trajectory.square().mean() + out.readout.square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert not torch.equal(prompt.detach(), start)
    assert model.weights_hash() == before
    with torch.no_grad():
        next(model.parameters()).add_(1e-3)
    assert model.weights_hash() != before


def test_weights_hash_covers_bf16_weights():
    model = backbone("qwen2_5_vl").to(torch.bfloat16)
    before = model.weights_hash()
    with torch.no_grad():
        model.decoder.proj.bias.add_(1.0)
    assert model.weights_hash() != before


def test_loads_from_a_local_directory(tmp_path):
    from clap.errors import ClapError
    from clap.planner.data import CameraSizes
    from clap.planner.qwen_planner import check_model_dir, load_parts
    from tests.fakes.planners import fake_data, tiny_qwen_backbone, tiny_template, write_tiny_vlm

    write_tiny_vlm("qwen3_vl", tmp_path, seed=3)
    in_memory = tiny_qwen_backbone("qwen3_vl", seed=3)
    loaded = load_parts(check_model_dir(tmp_path, "qwen3_vl"), "qwen3_vl").backbone(tiny_template(),
                                                                                    in_memory.decoder)
    assert loaded.weights_hash() == in_memory.weights_hash()
    assert loaded.n_layers == LAYERS and loaded.d_model == D and loaded.tokens == in_memory.tokens
    batch = loaded.inputs(fake_data(2, cfg=CameraSizes((32, 64), (16, 32))), [0, 1])
    prompt = torch.randn(1, 3, D)
    torch.testing.assert_close(loaded(batch, [prompt]).trajectory, in_memory(batch, [prompt]).trajectory)
    # the folder's tokenizer came along: the notice uses it
    assert loaded.notice(batch, ["construction"])["input_ids"].shape[1] == \
        batch["input_ids"].shape[1] + len(loaded.tokenizer(" Notice: construction."))
    with pytest.raises(ClapError, match="not a folder"):
        check_model_dir(tmp_path / "missing", "qwen3_vl")


def test_a_notice_inserts_real_tokens_before_the_queries(model):
    batch = fake_batch(2)
    noticed = model.notice(batch, ["stop_sign"])
    inserted = encode(" Notice: stop sign.")
    assert inserted == [VOCAB_WORDS[w] for w in ("notice", ":", "stop", "sign", ".")]
    ids = batch["input_ids"]
    expected = torch.cat([ids[:, :-N_QUERIES], torch.tensor([inserted] * 2), ids[:, -N_QUERIES:]], dim=1)
    assert torch.equal(noticed["input_ids"], expected)
    assert noticed["pixel_values"] is batch["pixel_values"]
    assert not torch.allclose(model(batch).trajectory, model(noticed).trajectory)
    emb = model.embed(noticed)
    assert emb.suffix.shape[1] == model.embed(batch).suffix.shape[1] + len(inserted)


def test_prompts_broadcast_and_the_embedding_keeps_its_layout(model):
    emb = model.embed(fake_batch(3))
    assert isinstance(emb, QwenVLEmbedded)
    n_visual = sum(t * h * w // 4 for t, h, w in GRIDS)
    assert emb.prefix.shape == (3, 3 + n_visual + 2 * len(GRIDS), D)
    assert emb.suffix.shape == (3, 3 + N_QUERIES, D) and emb.n_queries == N_QUERIES
    assert int(emb.layout.visual_mask.sum(1)[0]) == n_visual
    shared = torch.randn(1, 3, D)
    torch.testing.assert_close(model.run(emb, [shared]).trajectory,
                               model.run(emb, [shared.expand(3, -1, -1)]).trajectory)
    with pytest.raises(ValueError, match="deep prompts"):
        model.run(emb, [torch.randn(1, model.n_layers, 3, D)])


def test_bad_templates_are_refused_with_a_reason(model):
    batch = fake_batch(2)
    no_slot = {**batch, "input_ids": batch["input_ids"].masked_fill(batch["input_ids"] == TOKENS.slot, 7)}
    with pytest.raises(ValueError, match="exactly one prompt-slot token"):
        model.embed(no_slot)
    no_query = {**batch, "input_ids": batch["input_ids"].masked_fill(batch["input_ids"] == TOKENS.query, 7)}
    with pytest.raises(ValueError, match="query tokens"):
        model.embed(no_query)
    with pytest.raises(ValueError, match="image_grid_thw"):
        model.embed({**batch, "image_grid_thw": batch["image_grid_thw"][:, :2]})
    emb = model.embed(batch)
    plain = Embedded(emb.prefix, emb.suffix, emb.n_queries, emb.base)
    with pytest.raises(ValueError, match="QwenVLEmbedded"):
        model.run(plain)
    with pytest.raises(ValueError, match="layer"):
        model.run(emb, layer=LAYERS)


def test_camera_means_pool_each_images_rows_and_the_first_images_columns(model):
    emb = model.embed(fake_batch())
    got = model.camera_means(emb, front_columns=2)
    # by hand, from the image-token rows of the prefix in template order
    visual = emb.prefix[0][emb.layout.visual_mask[0]].float()
    counts = [t * h * w // 4 for t, h, w in GRIDS]
    images = visual.split(counts)
    t, h, w = GRIDS[0]
    first = images[0].reshape(t, h // 2, w // 2, -1)
    half = (w // 2 + 1) // 2  # tensor_split puts the odd column in the first group
    want = [x.mean(dim=0) for x in images] + [first[:, :, :half].mean(dim=(0, 1, 2)),
                                              first[:, :, half:].mean(dim=(0, 1, 2))]
    assert got.shape == (3, len(GRIDS) + 2, emb.prefix.shape[-1])
    torch.testing.assert_close(got[0], torch.stack(want))
    assert not torch.allclose(got[0, 0], got[0, 1])  # the cameras' rows differ
