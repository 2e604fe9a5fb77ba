"""A tiny random Qwen-Image-Edit pipeline built offline: the real ``QwenImageEditPipeline`` class around a two-layer
MMDiT, a small VAE, a one-layer Qwen2.5-VL text encoder, a byte-level ``Qwen2Tokenizer`` read from a vocab.json and
merges.txt written here, and the image-only processor clap loads real folders with (no torchvision, so no video
processor).

Sizes are chosen for speed on a CPU, not fidelity. The pipeline resizes every input to about 1 MP (128x72 and
1920x1080 both become 1376x768), and at that size the VAE is the cost: on two cores, four images take ~12 s to
encode and decode, over half of it in the per-pixel RMS norm over channels, a strided reduction on
channels-first tensors. Hence a VAE that downsamples 16x (the real one 8x: 1,032 packed tokens per image instead of
4,128), optional channels-last conv weights (the norm then reduces over contiguous memory: ~3x faster, the same
numbers up to float rounding), and ``small_working_area`` for tests that need many edits.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import numpy as np
import torch

# Qwen's chat and vision markers: the edit pipeline's prompt template uses the first six; the processor looks up
# the video marker's id even though nothing here makes videos
SPECIAL_TOKENS = ("<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|image_pad|>",
                  "<|vision_end|>", "<|video_pad|>")
# a few merges so the BPE model merges something: "Ġ" is the byte-level space
MERGES = (("Ġ", "t"), ("h", "e"), ("Ġt", "he"), ("i", "n"), ("a", "r"))

TEXT_HIDDEN = 32  # the text encoder's width is the MMDiT's joint attention width
Z_DIM = 4  # VAE latent channels; the MMDiT reads 2x2 patches of them (4 * Z_DIM inputs)
PATCH, MERGE, TEMPORAL = 4, 2, 2  # the vision tower's patching (the real one: 14, 2, 2)
VISION_MAX_PIXELS = 64 * 64  # the text encoder sees a ~84 x 48 thumbnail: about 15 image tokens after the merge


def write_byte_level_vocab(folder: Path) -> Path:
    """vocab.json and merges.txt of a byte-level BPE: the 256 byte symbols, the merged pairs, then the markers."""
    from tokenizers import pre_tokenizers

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    symbols = [*sorted(pre_tokenizers.ByteLevel.alphabet()), *("".join(pair) for pair in MERGES), *SPECIAL_TOKENS]
    (folder / "vocab.json").write_text(json.dumps({s: i for i, s in enumerate(symbols)}, ensure_ascii=False))
    (folder / "merges.txt").write_text("#version: 0.2\n" + "".join(f"{a} {b}\n" for a, b in MERGES))
    return folder


def tiny_tokenizer(folder: Path):
    """A ``Qwen2Tokenizer`` loaded from the files written into ``folder``, its markers declared special."""
    from transformers import Qwen2Tokenizer

    tokenizer = Qwen2Tokenizer.from_pretrained(write_byte_level_vocab(folder), local_files_only=True)
    tokenizer.add_special_tokens({"additional_special_tokens": list(SPECIAL_TOKENS[1:])})
    return tokenizer


def tiny_processor(tokenizer):
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    from clap.augment.qwen import image_only_processor

    images = Qwen2VLImageProcessorPil(patch_size=PATCH, merge_size=MERGE, temporal_patch_size=TEMPORAL,
                                      min_pixels=(PATCH * MERGE) ** 2, max_pixels=VISION_MAX_PIXELS)
    return image_only_processor(images, tokenizer)


def tiny_text_encoder(tokenizer, seed: int = 0):
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

    marker = tokenizer.convert_tokens_to_ids
    end_of_text = marker("<|endoftext|>")
    config = Qwen2_5_VLConfig(
        text_config=dict(vocab_size=len(tokenizer), hidden_size=TEXT_HIDDEN, intermediate_size=2 * TEXT_HIDDEN,
                         num_hidden_layers=1, num_attention_heads=2, num_key_value_heads=1,
                         max_position_embeddings=4096, bos_token_id=end_of_text, eos_token_id=end_of_text,
                         # M-RoPE sections (time, height, width) sum to head_dim / 2 = 8
                         rope_parameters={"rope_type": "default", "mrope_section": [2, 3, 3], "rope_theta": 10000.0}),
        vision_config=dict(depth=1, hidden_size=16, intermediate_size=32, num_heads=2, patch_size=PATCH,
                           spatial_merge_size=MERGE, temporal_patch_size=TEMPORAL, window_size=4 * PATCH * MERGE,
                           fullatt_block_indexes=[0], out_hidden_size=TEXT_HIDDEN),
        image_token_id=marker("<|image_pad|>"), video_token_id=marker("<|video_pad|>"),
        vision_start_token_id=marker("<|vision_start|>"), vision_end_token_id=marker("<|vision_end|>"))
    torch.manual_seed(seed)
    return Qwen2_5_VLForConditionalGeneration(config).eval()


def tiny_vae(seed: int = 0, channels_last: bool = False):
    """Five levels with four 2x downsamplings: 16x spatially (the pipeline reads the factor as
    2 ** len(temperal_downsample)). ``channels_last`` stores the conv weights channels-last, which makes every
    activation channels-last too (equal up to float rounding); a saved copy loads channels-first again."""
    from diffusers import AutoencoderKLQwenImage

    torch.manual_seed(seed)
    vae = AutoencoderKLQwenImage(base_dim=4, z_dim=Z_DIM, dim_mult=[1, 1, 1, 1, 1], num_res_blocks=1,
                                 temperal_downsample=[False] * 4, latents_mean=[0.0] * Z_DIM,
                                 latents_std=[1.0] * Z_DIM).eval()
    return to_channels_last(vae) if channels_last else vae


def to_channels_last(vae):
    """Stores ``vae``'s 3-D conv weights channels-last, in place; convolutions then return channels-last tensors."""
    for p in vae.parameters():
        if p.dim() == 5:
            p.data = p.data.contiguous(memory_format=torch.channels_last_3d)
    return vae


def tiny_transformer(seed: int = 0):
    from diffusers import QwenImageTransformer2DModel

    torch.manual_seed(seed)
    # rotary axes (frame, height, width) split the 16-wide head
    return QwenImageTransformer2DModel(patch_size=2, in_channels=4 * Z_DIM, out_channels=Z_DIM, num_layers=2,
                                       attention_head_dim=16, num_attention_heads=2,
                                       joint_attention_dim=TEXT_HIDDEN, axes_dims_rope=(8, 4, 4)).eval()


def tiny_edit_pipeline(tokenizer_folder: Path, seed: int = 0, channels_last: bool = False):
    """The real ``QwenImageEditPipeline`` around tiny random parts; ``tokenizer_folder`` receives the vocabulary."""
    from diffusers import FlowMatchEulerDiscreteScheduler, QwenImageEditPipeline

    tokenizer = tiny_tokenizer(tokenizer_folder)
    return QwenImageEditPipeline(
        scheduler=FlowMatchEulerDiscreteScheduler(), vae=tiny_vae(seed, channels_last),
        text_encoder=tiny_text_encoder(tokenizer, seed), tokenizer=tokenizer, processor=tiny_processor(tokenizer),
        transformer=tiny_transformer(seed))


@contextlib.contextmanager
def small_working_area(shrink: int = 16):
    """Within this block the edit pipeline works at 1 MP / ``shrink`` instead of 1 MP (16: 352x192 for 16:9).

    The pipeline sizes its work with a module-level ``calculate_dimensions(1024 * 1024, aspect)`` and offers no
    argument for it; everything else (the resize of a batch to one size, the VAE, the packing, the denoising loop,
    the output) runs unchanged, and the editor never assumes the working size."""
    from diffusers.pipelines.qwenimage import pipeline_qwenimage_edit as module

    real = module.calculate_dimensions
    module.calculate_dimensions = lambda area, ratio: real(area // shrink, ratio)
    try:
        yield
    finally:
        module.calculate_dimensions = real


class RecordingPipeline:
    """Forwards to a pipeline and keeps each ``__call__``'s keyword arguments and output images."""

    def __init__(self, pipeline):
        self._pipeline = pipeline
        self.calls: list[dict] = []
        self.outputs: list[np.ndarray] = []

    def __call__(self, **kwargs):
        result = self._pipeline(**kwargs)
        self.calls.append(kwargs)
        self.outputs.append(np.asarray(result.images).copy())
        return result

    def __getattr__(self, name):
        return getattr(self._pipeline, name)


def camera_images(n: int, height: int, width: int, seed: int = 0) -> list[np.ndarray]:
    """``n`` distinct BGR uint8 camera frames: smooth colour gradients plus noise, each camera its own tint."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width]
    frames = []
    for i in range(n):
        base = np.stack([x * 255 / max(width - 1, 1), y * 255 / max(height - 1, 1),
                         np.full_like(x, 40 * i, dtype=float)], axis=-1)
        frames.append(np.clip(base + rng.normal(0, 20, base.shape), 0, 255).astype(np.uint8))
    return frames
