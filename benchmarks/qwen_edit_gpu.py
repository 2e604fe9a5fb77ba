"""Seconds per 4-camera timestamp for the Qwen-Image-Edit rain/dusk editor, and its peak GPU memory.

Each timestamp is four synthetic 1920x1080 camera frames (colour gradients with noise: the edit's cost does not
depend on the content) edited through ``QwenImageEditor.edit``, the pipeline's own path: one batched call, four
generators, the resize back. One timestamp warms up; the figure is the median over the next ``--timestamps``.

Three sources of weights:
  --model-dir DIR   a local Qwen/Qwen-Image-Edit folder (real weights, ~58 GB in bf16); --lora adds a Lightning
                    LoRA file (8 steps without CFG unless --steps / --cfg say otherwise)
  --full-size       the real configuration (20.4 B MMDiT, Qwen2.5-VL-7B text encoder, the 16-channel VAE) with
                    random bf16 weights: the time and memory of the real thing where no weights can be had. The
                    tokenizer is the tests' byte-level one, so the text prompt is ~4x longer in tokens than with
                    Qwen's (a few hundred tokens beside the ~1,350 of the image)
  --tiny            the tests' tiny random pipeline: a dry run of this script (seconds on a GPU; on two CPU
                    cores ~10 s a timestamp, nearly all of it the VAE at 1 MP)

The model card's 50 steps with CFG (two MMDiT passes a step) make a timestamp take minutes on one GPU: start with
--timestamps 1, or time Lightning's cost with --steps 8 --cfg 1 (the step count scales the MMDiT's share linearly).
Loading real weights without the accelerate package makes diffusers build each model with random weights first
(minutes for the 20 B MMDiT on a CPU) before reading the files.

Usage: python -m benchmarks.qwen_edit_gpu --model-dir /models/Qwen-Image-Edit [--lora L.safetensors] [--steps N]
       python -m benchmarks.qwen_edit_gpu --full-size --steps 8 --cfg 1 --timestamps 3
       python -m benchmarks.qwen_edit_gpu --tiny --device cpu --timestamps 2
Prints one JSON object; --out also writes it to a file.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

# Qwen/Qwen-Image-Edit's text encoder (Qwen2.5-VL-7B-Instruct's config.json) and its processor's settings; the
# MMDiT's and the VAE's constructor defaults in diffusers are the released configuration
TEXT_ENCODER_7B = {
    "text": dict(hidden_size=3584, intermediate_size=18944, num_hidden_layers=28, num_attention_heads=28,
                 num_key_value_heads=4, vocab_size=152064, max_position_embeddings=128000, rms_norm_eps=1e-6,
                 rope_parameters={"rope_type": "default", "mrope_section": [16, 24, 24], "rope_theta": 1000000.0}),
    "vision": dict(depth=32, hidden_size=1280, intermediate_size=3420, num_heads=16, patch_size=14,
                   spatial_merge_size=2, temporal_patch_size=2, window_size=112, fullatt_block_indexes=[7, 15, 23, 31],
                   out_hidden_size=3584),
}
PROCESSOR = dict(patch_size=14, merge_size=2, temporal_patch_size=2, min_pixels=3136, max_pixels=12845056)


def synthetic_cameras(n: int, height: int, width: int, seed: int) -> list[np.ndarray]:
    """``n`` BGR uint8 frames: a gradient per camera plus noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    frames = []
    for i in range(n):
        base = np.stack([x * (255 / width), y * (255 / height), np.full_like(x, 60.0 * i)], axis=-1)
        frames.append(np.clip(base + rng.normal(0, 25, base.shape), 0, 255).astype(np.uint8))
    return frames


def full_size_pipeline(device: str, workdir: Path):
    """The released Qwen-Image-Edit architecture with random weights, built in bf16 directly on ``device``."""
    import torch
    from diffusers import (AutoencoderKLQwenImage, FlowMatchEulerDiscreteScheduler, QwenImageEditPipeline,
                           QwenImageTransformer2DModel)
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    from clap.augment.qwen import image_only_processor
    from tests.fixtures.qwen_edit_models import tiny_tokenizer

    tokenizer = tiny_tokenizer(workdir / "tokenizer")
    marker = tokenizer.convert_tokens_to_ids
    config = Qwen2_5_VLConfig(text_config=TEXT_ENCODER_7B["text"], vision_config=TEXT_ENCODER_7B["vision"],
                              image_token_id=marker("<|image_pad|>"), video_token_id=marker("<|video_pad|>"),
                              vision_start_token_id=marker("<|vision_start|>"),
                              vision_end_token_id=marker("<|vision_end|>"))
    default_dtype = torch.get_default_dtype()
    torch.manual_seed(0)
    try:
        # random init straight into bf16 on the device: 29 B parameters would not fit in float32 first
        torch.set_default_dtype(torch.bfloat16)
        with torch.device(device):
            transformer = QwenImageTransformer2DModel().eval()
            text_encoder = Qwen2_5_VLForConditionalGeneration(config).eval()
            vae = AutoencoderKLQwenImage().eval()
    finally:
        torch.set_default_dtype(default_dtype)
    processor = image_only_processor(Qwen2VLImageProcessorPil(**PROCESSOR), tokenizer)
    return QwenImageEditPipeline(scheduler=FlowMatchEulerDiscreteScheduler(), vae=vae, text_encoder=text_encoder,
                                 tokenizer=tokenizer, processor=processor, transformer=transformer)


def build_editor(args, workdir: Path):
    """(editor, description of the weights)."""
    from clap.augment.qwen import DEFAULT_CFG, DEFAULT_STEPS, LIGHTNING_STEPS, QwenEditSettings, QwenImageEditor

    if args.model_dir:
        editor = QwenImageEditor.from_pretrained(args.model_dir, device=args.device, steps=args.steps,
                                                 true_cfg_scale=args.cfg, lora=args.lora)
        lora = f" + LoRA {args.lora}" if args.lora else ""
        return editor, f"{args.model_dir} (weights digest {editor.model}){lora}"
    if args.lora:
        raise SystemExit("--lora needs --model-dir: a LoRA is trained for the released weights")
    if args.tiny:
        from tests.fixtures.qwen_edit_models import tiny_edit_pipeline

        # channels-last VAE weights: equal up to float rounding, ~3x faster on a CPU (tests/fixtures/qwen_edit_models.py)
        pipeline, what = tiny_edit_pipeline(workdir / "tokenizer", channels_last=True), "tiny random pipeline"
        steps, cfg = args.steps or 2, args.cfg or DEFAULT_CFG
    else:
        pipeline, what = full_size_pipeline(args.device, workdir), "released configuration, random bf16 weights"
        steps = args.steps or (DEFAULT_STEPS if (args.cfg or DEFAULT_CFG) > 1 else LIGHTNING_STEPS)
        cfg = args.cfg or DEFAULT_CFG
    settings = QwenEditSettings(steps=steps, true_cfg_scale=cfg)
    return QwenImageEditor(pipeline.to(args.device), model=what, settings=settings), what


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--model-dir", type=Path, help="a local Qwen-Image-Edit pipeline folder")
    source.add_argument("--full-size", action="store_true", help="the released configuration, random weights")
    source.add_argument("--tiny", action="store_true", help="the tests' tiny random pipeline (a dry run)")
    parser.add_argument("--lora", type=Path, default=None, help="a Lightning LoRA .safetensors file")
    parser.add_argument("--steps", type=int, default=None, help="denoising steps (default: 50, 8 with --lora, "
                                                                 "2 with --tiny)")
    parser.add_argument("--cfg", type=float, default=None, help="true CFG scale (default: 4, 1 with --lora)")
    parser.add_argument("--timestamps", type=int, default=5, help="timed timestamps after one warm-up")
    parser.add_argument("--cameras", type=int, default=4)
    parser.add_argument("--size", default="1920x1080", help="camera WIDTHxHEIGHT")
    parser.add_argument("--condition", default="rain", choices=("rain", "dusk"))
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args(argv)

    import torch

    from clap.augment.presets import draw_preset

    on_gpu = args.device.startswith("cuda")
    if on_gpu and not torch.cuda.is_available():
        raise SystemExit("no CUDA device here: pass --device cpu (with --tiny) for a dry run")
    width, height = (int(v) for v in args.size.lower().split("x"))
    with tempfile.TemporaryDirectory(prefix="qwen-edit-bench-") as tmp:
        t0 = time.perf_counter()
        editor, what = build_editor(args, Path(tmp))
        load_s = time.perf_counter() - t0
        if on_gpu:
            torch.cuda.synchronize()
            load_peak = torch.cuda.max_memory_allocated() / 2**30
            torch.cuda.reset_peak_memory_stats()
        seconds = []
        for t in range(args.timestamps + 1):  # the first is the warm-up
            preset = draw_preset(args.condition, f"bench-{t}", seed=0)
            images = synthetic_cameras(args.cameras, height, width, seed=t)
            start = time.perf_counter()
            edits = editor.edit(images, preset, preset.image_seeds(args.cameras))
            if on_gpu:
                torch.cuda.synchronize()
            seconds.append(time.perf_counter() - start)
            assert [e.shape for e in edits] == [im.shape for im in images]
    pipeline = editor.pipeline
    doc = {
        "command": "python -m benchmarks.qwen_edit_gpu " + " ".join(argv if argv is not None else sys.argv[1:]),
        "device": torch.cuda.get_device_name(0) if on_gpu else f"CPU {platform.processor() or platform.machine()} "
                                                              f"({torch.get_num_threads()} threads)",
        "when": f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC",
        "torch": torch.__version__,
        "weights": what,
        "dtype": str(pipeline.transformer.dtype).removeprefix("torch."),
        "parameters": {name: sum(p.numel() for p in getattr(pipeline, name).parameters())
                       for name in ("transformer", "text_encoder", "vae")},
        "steps": editor.settings.steps, "true_cfg_scale": editor.settings.true_cfg_scale,
        "cameras": args.cameras, "size": f"{width}x{height}",
        "load_s": round(load_s, 2),
        "warmup_s": round(seconds[0], 3),
        "seconds_per_timestamp": round(statistics.median(seconds[1:]), 3) if args.timestamps else None,
        "seconds_each": [round(s, 3) for s in seconds[1:]],
        "peak_gpu_gib": round(torch.cuda.max_memory_allocated() / 2**30, 2) if on_gpu else None,
        "weights_gpu_gib": round(load_peak, 2) if on_gpu else None,
    }
    print(json.dumps(doc, indent=2))
    if args.out:
        args.out.write_text(json.dumps(doc, indent=2))
    return doc


if __name__ == "__main__":
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    main()
