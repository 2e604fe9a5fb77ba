"""The cost the paper's regime implies per roadblock: a real-size Qwen2.5-VL-3B configuration (random bf16 weights:
time and memory do not need trained ones) on one GPU, one roadblock's stage 1 and stage 2 steps with and without
the prefix cache, seconds per step and peak memory.

The model is built from the public Qwen2.5-VL-3B-Instruct configuration (text: 36 layers, d 2048, 16 heads, 2 KV
heads, MLP 11008; vision: 32 blocks, d 1280, patch 14, 2 x 2 merge) with random weights on the device, in bf16; the
decoder reads the query rows in float32. Frames are synthetic at the template's camera sizes (four cameras, CAM_F0
at --front-size), read through the real frame encoder, so the prefix is as long as the pipeline's. Every step goes
through the pipeline's own code (clap.train.stage1 / stage2, benchmarks/steps.py); the per-roadblock estimate is
seconds per step x steps per epoch x epochs of the paper's budget (50 + 100 epochs, batch 32).

Usage: python -m benchmarks.vlm_gpu [--frames 80] [--front-size 224x448] [--side-size 112x224] [--repeats 5]
       [--out FILE.json]
       python -m benchmarks.vlm_gpu --quick     # a tiny configuration on the CPU: checks the script runs
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

# Qwen2.5-VL-3B-Instruct's config.json (the public model card's): what the timing depends on
QWEN2_5_VL_3B = {
    "text": dict(hidden_size=2048, intermediate_size=11008, num_hidden_layers=36, num_attention_heads=16,
                 num_key_value_heads=2, vocab_size=151936, max_position_embeddings=128000, rms_norm_eps=1e-6,
                 rope_parameters={"rope_type": "default", "mrope_section": [16, 24, 24], "rope_theta": 1000000.0}),
    "vision": dict(depth=32, hidden_size=1280, intermediate_size=3420, num_heads=16, patch_size=14,
                   spatial_merge_size=2, temporal_patch_size=2, window_size=112, fullatt_block_indexes=[7, 15, 23, 31],
                   out_hidden_size=2048),
}
TINY = {
    "text": dict(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
                 num_key_value_heads=2, vocab_size=300, max_position_embeddings=4096, bos_token_id=256,
                 eos_token_id=256,
                 rope_parameters={"rope_type": "default", "mrope_section": [2, 3, 3], "rope_theta": 10000.0}),
    "vision": dict(depth=1, hidden_size=32, intermediate_size=64, num_heads=2, patch_size=4, spatial_merge_size=2,
                   temporal_patch_size=2, window_size=16, fullatt_block_indexes=[0], out_hidden_size=64),
}


def _size(text: str) -> tuple[int, int]:
    h, w = (int(x) for x in text.lower().split("x"))
    return h, w


def build(spec: dict, device: str, dtype, template):
    """The frozen backbone: a random Qwen2.5-VL of ``spec`` on ``device``, the byte-level tokenizer and the image
    processor the tests use (no tokenizer can be downloaded; the timing does not depend on which ids text gets)."""
    import torch
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    from clap.planner.qwen_planner import VLMParts, make_decoder
    from tests.fakes.planners import QWEN_IDS, byte_level_tokenizer

    vision = spec["vision"]
    config = Qwen2_5_VLConfig(text_config=spec["text"], vision_config=vision, **QWEN_IDS)
    torch.manual_seed(0)
    with torch.device(device):
        model = Qwen2_5_VLForConditionalGeneration(config).to(dtype).eval()
    merge, patch = vision["spatial_merge_size"], vision["patch_size"]
    processor = Qwen2VLImageProcessorPil(patch_size=patch, merge_size=merge,
                                         temporal_patch_size=vision["temporal_patch_size"],
                                         min_pixels=(patch * merge) ** 2, max_pixels=1 << 24)
    parts = VLMParts.of(model, byte_level_tokenizer(), processor)
    decoder = make_decoder(spec["text"]["hidden_size"], template.n_queries, 256).to(device)
    return parts.backbone(template, decoder)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=80)
    parser.add_argument("--front-size", default="224x448")
    parser.add_argument("--side-size", default="112x224")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=None, help="also write the figures as JSON")
    parser.add_argument("--quick", action="store_true", help="a tiny configuration on the CPU")
    args = parser.parse_args(argv)

    import torch

    from benchmarks.prefix_cache import synthetic_roadblock
    from benchmarks.steps import step_variants, time_steps
    from clap.methods.settings import ClapSettings
    from clap.planner.qwen_settings import QwenTemplate

    if args.quick:
        spec, device, dtype = TINY, "cpu", torch.float32
        template = QwenTemplate(front_hw=(32, 64), side_hw=(16, 32), suffix_tokens=256, n_queries=8)
        frames, repeats = 8, 1
    else:
        if not torch.cuda.is_available():
            raise SystemExit("benchmarks.vlm_gpu needs a CUDA device (--quick runs a tiny configuration on the CPU)")
        spec, device, dtype = QWEN2_5_VL_3B, "cuda", torch.bfloat16
        template = QwenTemplate(front_hw=_size(args.front_size), side_hw=_size(args.side_size), suffix_tokens=256,
                                n_queries=8)
        frames, repeats = args.frames, args.repeats
    settings = ClapSettings()  # the paper's budget: m = n = 50 rows, batch 32, 50 + 100 epochs
    memory = device == "cuda"
    t0 = time.perf_counter()
    model = build(spec, device, dtype, template)
    build_s = time.perf_counter() - t0
    n_params = sum(p.numel() for p in model.parameters())
    if memory:
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    inputs = synthetic_roadblock(model, frames)
    if memory:
        torch.cuda.synchronize()
    prepare_s = time.perf_counter() - t0
    prefix_rows = inputs.emb.prefix.shape[1]
    kv_gib = sum(k.numel() * k.element_size() + v.numel() * v.element_size() for k, v in inputs.cache.kv) / 2**30
    prepare_peak = torch.cuda.max_memory_allocated() / 2**30 if memory else None
    before = model.weights_hash()
    steps = time_steps(model, step_variants(model, inputs, settings), repeats, warmup=1, memory=memory)
    assert model.weights_hash() == before, "the frozen weights changed"
    per_epoch = math.ceil(frames / settings.batch_size)

    def roadblock_s(kind: str, cached: bool) -> float:
        name = f"stage {1 if kind == 'stage1' else 2}, {'prefix cached' if cached else 'uncached'}"
        epochs = settings.stage1_epochs if kind == "stage1" else settings.stage2_epochs
        return steps[name]["seconds"] * per_epoch * epochs

    machine = (torch.cuda.get_device_name(0) if memory else f"CPU {platform.processor() or platform.machine()}")
    print(f"Command: `python -m benchmarks.vlm_gpu {' '.join(argv if argv is not None else sys.argv[1:])}`")
    print(f"Machine: {machine}; {platform.node()}; torch {torch.__version__}; "
          f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC")
    print(f"Model: {'Qwen2.5-VL-3B configuration' if not args.quick else 'tiny configuration'}, random weights in "
          f"{str(dtype).removeprefix('torch.')}, {n_params / 1e9:.2f} B parameters, built in {build_s:.0f} s")
    print(f"Roadblock: {frames} frames, prefix {prefix_rows} rows a frame; prepared (embedded + prefix cached) in "
          f"{prepare_s:.1f} s; the cache holds {kv_gib:.2f} GiB"
          + (f"; peak {prepare_peak:.1f} GiB while preparing" if memory else ""))
    print(f"Steps: batch {settings.batch_size}, m = n = {settings.m}; median of {repeats} interleaved repeats\n")
    print("| step | s | peak GiB |\n|---|---|---|")
    for name, t in steps.items():
        print(f"| {name} | {t['seconds']:.3f} | {t.get('peak_gib', float('nan')):.1f} |")
    print(f"\nOne roadblock at the paper's budget ({settings.stage1_epochs} + {settings.stage2_epochs} epochs, "
          f"{per_epoch} steps an epoch): stage 1 {roadblock_s('stage1', False):.0f} s uncached, "
          f"{roadblock_s('stage1', True):.0f} s cached; stage 2 {roadblock_s('stage2', False):.0f} s uncached, "
          f"{roadblock_s('stage2', True):.0f} s cached")
    if args.out:
        args.out.write_text(json.dumps({"machine": machine, "frames": frames, "prefix_rows": prefix_rows,
                                        "parameters": n_params, "prepare_s": prepare_s, "cache_gib": kv_gib,
                                        "prepare_peak_gib": prepare_peak, "steps": steps,
                                        "roadblock_s": {f"{k}_{'cached' if c else 'uncached'}": roadblock_s(k, c)
                                                        for k in ("stage1", "stage2") for c in (False, True)}},
                                       indent=2))


if __name__ == "__main__":
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    main()
