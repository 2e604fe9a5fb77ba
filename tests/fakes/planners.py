"""The planner fakes every test shares: a tiny random reference planner and its data, one roadblock's training
inputs, and tiny random Qwen2.5-VL / Qwen3-VL models built offline from configs (with a local byte-level tokenizer
and image processor, so a saved folder loads like a real model directory)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from clap.planner.data import PlannerData
from clap.planner.reference import PlannerConfig, ReferencePlanner

# ------------------------------------------------------------------------------------------- reference planner
CFG = PlannerConfig(d_model=32, n_layers=2, n_heads=2, front_hw=(32, 64), side_hw=(16, 32), max_filler=4)


def fake_data(n: int = 24, seed: int = 0, cfg: PlannerConfig = CFG) -> PlannerData:
    g = torch.Generator().manual_seed(seed)
    speed = torch.rand(n, generator=g) * 10
    future = torch.zeros(n, 8, 3)
    future[..., 0] = speed[:, None] * 0.5 * torch.arange(1, 9)
    future[..., 1] = 0.2 * torch.arange(1, 9) ** 1.5  # a bend constant velocity cannot follow
    return PlannerData(
        tokens=[f"t{i}" for i in range(n)], roadblock_ids=["rb"] * n,
        front=torch.randint(0, 255, (n, 3, *cfg.front_hw), generator=g, dtype=torch.uint8),
        side=torch.randint(0, 255, (n, 3, 3, *cfg.side_hw), generator=g, dtype=torch.uint8),
        command=torch.ones(n, dtype=torch.long), ego=torch.stack([speed, *torch.zeros(3, n)], dim=1),
        history=torch.zeros(n, 4, 3), future=future,
    )


def random_planner(seed: int = 0, frozen: bool = False, cfg: PlannerConfig = CFG) -> ReferencePlanner:
    """A planner (tiny by default) with every matrix random: the zero-initialised head would hide gradient paths."""
    torch.manual_seed(seed)
    m = ReferencePlanner(cfg)
    for p in m.parameters():
        if p.dim() > 1:
            torch.nn.init.normal_(p, std=0.05)
        p.requires_grad_(not frozen)
    return m.eval()


def roadblock(model, n: int = 24, seed: int = 2, every: int = 3):
    """(data, inputs) of one roadblock: every ``every``-th frame challenging, and those frames brake (the planner's
    prior gets them wrong); fine-label code 1 on challenging frames, 0 on normal ones."""
    from clap.train.batching import prepare

    data = fake_data(n, seed=seed)
    challenging = torch.zeros(n, dtype=torch.bool)
    challenging[::every] = True
    future = data.future.clone()
    future[challenging, :, 0] *= 0.3
    labels = challenging.long()
    return data, prepare(model, model.inputs(data, np.arange(n)), future, challenging, labels)


# ----------------------------------------------------------------------------------------------- tiny Qwen-VL
D, LAYERS = 64, 2
# the byte-level tokenizer's 256 byte tokens come first; the model's vocabulary leaves room after its specials
SPECIALS = ("<|endoftext|>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>", "<|video_pad|>")
VOCAB = 300
PATCH, MERGE, TEMPORAL = 4, 2, 2

_TEXT = dict(vocab_size=VOCAB, hidden_size=D, intermediate_size=2 * D, num_hidden_layers=LAYERS, num_attention_heads=4,
             num_key_value_heads=2, max_position_embeddings=4096, bos_token_id=256, eos_token_id=256,
             initializer_range=0.1)  # larger than the default 0.02 so differences are well above float noise
_VISION = dict(depth=1, hidden_size=32, intermediate_size=64, num_heads=2, patch_size=PATCH, spatial_merge_size=MERGE,
               temporal_patch_size=TEMPORAL, out_hidden_size=D)
QWEN_IDS = dict(image_token_id=259, video_token_id=260, vision_start_token_id=257, vision_end_token_id=258)


def tiny_vlm(family: str, seed: int = 0):
    """A random two-layer VLM of the given family; M-RoPE sections sum to head_dim / 2 = 8."""
    from transformers import (Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration, Qwen3VLConfig,
                              Qwen3VLForConditionalGeneration)

    torch.manual_seed(seed)
    if family == "qwen2_5_vl":
        cfg = Qwen2_5_VLConfig(
            text_config={**_TEXT, "rope_parameters": {"rope_type": "default", "mrope_section": [2, 3, 3],
                                                     "rope_theta": 10000.0}},
            vision_config={**_VISION, "window_size": 16, "fullatt_block_indexes": [0]}, **QWEN_IDS)
        return Qwen2_5_VLForConditionalGeneration(cfg).eval()
    cfg = Qwen3VLConfig(
        text_config={**_TEXT, "head_dim": D // 4, "rope_parameters": {
            "rope_type": "default", "mrope_section": [4, 2, 2], "mrope_interleaved": True, "rope_theta": 10000.0}},
        vision_config={**_VISION, "num_position_embeddings": 16, "deepstack_visual_indexes": [0]}, **QWEN_IDS)
    return Qwen3VLForConditionalGeneration(cfg).eval()


def byte_level_tokenizer():
    """A byte-level BPE tokenizer with no merges (every byte one token) and Qwen's special tokens after the bytes:
    any text tokenises, offline, the way a real Qwen tokenizer's file would load."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    alphabet = pre_tokenizers.ByteLevel.alphabet()
    vocab = {ch: i for i, ch in enumerate(sorted(alphabet))}
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[]))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    tok.decoder = decoders.ByteLevel()
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, eos_token="<|endoftext|>", pad_token="<|endoftext|>")
    fast.add_special_tokens({"additional_special_tokens": list(SPECIALS[1:])})
    assert fast.convert_tokens_to_ids("<|image_pad|>") == QWEN_IDS["image_token_id"]
    return fast


def write_tiny_vlm(family: str, out: Path, seed: int = 0) -> Path:
    """A tiny random VLM saved as a Hugging Face model folder: weights, config, tokenizer and image processor."""
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    out = Path(out)
    tiny_vlm(family, seed).save_pretrained(out)
    byte_level_tokenizer().save_pretrained(out)
    processor = Qwen2VLImageProcessorPil(patch_size=PATCH, merge_size=MERGE, temporal_patch_size=TEMPORAL,
                                         min_pixels=PATCH * PATCH * MERGE * MERGE, max_pixels=1 << 20)
    processor.save_pretrained(out)
    # the folder must say what it is, as a real download does
    assert json.loads((out / "config.json").read_text())["model_type"] == family
    return out


def tiny_template(**changes):
    """The Qwen template for the tiny models: cameras of a few patches, room for the byte-level tokenizer's text."""
    from clap.planner.qwen_settings import QwenTemplate

    return QwenTemplate(**{"front_hw": (32, 64), "side_hw": (16, 32), "suffix_tokens": 256, "n_queries": 4,
                           **changes})


def tiny_qwen_backbone(family: str, seed: int = 0, template=None, decoder_hidden: int = 16):
    """A frozen tiny Qwen-VL backbone that reads PlannerData through the real frame encoder, built in memory."""
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    from clap.planner.qwen_planner import VLMParts, make_decoder

    template = template or tiny_template()
    processor = Qwen2VLImageProcessorPil(patch_size=PATCH, merge_size=MERGE, temporal_patch_size=TEMPORAL,
                                         min_pixels=PATCH * PATCH * MERGE * MERGE, max_pixels=1 << 20)
    parts = VLMParts.of(tiny_vlm(family, seed), byte_level_tokenizer(), processor)
    torch.manual_seed(seed + 100)
    return parts.backbone(template, make_decoder(D, template.n_queries, decoder_hidden))


def ingested_world(out: Path, preset_name="tiny", seed: int = 0) -> tuple[Path, Path]:
    """(world folder, catalog root): a world written and every split ingested through the library, no Prefect.
    ``preset_name``: a preset's name, or a WorldPreset."""
    from clap.catalog import Catalog
    from clap.sim.catalog import ingest_world
    from clap.sim.presets import preset
    from clap.sim.world import generate_world

    world, root = Path(out) / "world", Path(out) / "catalog"
    generate_world(preset(preset_name) if isinstance(preset_name, str) else preset_name, seed, world,
                   show_progress=False)
    ingest_world(world, Catalog(root), "tests")
    return world, root
