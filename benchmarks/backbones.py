"""Seconds per roadblock of `clap_paper` and `clap` on tiny random Qwen2.5-VL and Qwen3-VL backbones on the CPU,
beside the reference planner: what the backbone seam costs where no VLM weights and no GPU are at hand.

Each backbone trains one synthetic roadblock (frames of the tiny models' camera sizes, about 40% challenging)
with the run's budget for every method (m = n = 50 rows, 50 + 100 epochs unless --quick), through the same
recipes as the pipeline, its frames prepared once (embedded and prefix-cached) as a prompt job prepares them; then
one stage-1 and one stage-2 step with and without the prefix cache. The tiny VLMs (two layers, d = 64) are built
from configs (tests/fakes/planners.py), so the figures measure the adapter's overhead, not a real VLM's cost: that
is benchmarks/vlm_gpu.py's.

Usage: python -m benchmarks.backbones [--frames 80] [--repeats 5] [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from datetime import datetime, timezone


def _backbones():
    from benchmarks.prefix_cache import frozen_random_planner
    from clap.planner.reference import PlannerConfig
    from tests.fakes.planners import tiny_qwen_backbone

    reference = frozen_random_planner(PlannerConfig(front_hw=(32, 64), side_hw=(16, 32)))
    return {"reference (d 64, 3 blocks)": reference,
            "qwen2_5_vl (tiny: d 64, 2 layers)": tiny_qwen_backbone("qwen2_5_vl"),
            "qwen3_vl (tiny: d 64, 2 layers)": tiny_qwen_backbone("qwen3_vl")}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=80)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="12 frames, 2 + 2 epochs, 4 + 4 rows, 1 repeat")
    args = parser.parse_args(argv)

    import torch

    from benchmarks.prefix_cache import synthetic_roadblock
    from benchmarks.steps import step_variants, time_steps
    from clap.methods.registry import METHODS
    from clap.methods.settings import ClapSettings
    from clap.train.recipes import train_method

    torch.set_num_threads(max(1, os.cpu_count() or 1))
    budget = ClapSettings(m=4, n=4, stage1_epochs=2, stage2_epochs=2) if args.quick else ClapSettings()
    frames, repeats = (12, 1) if args.quick else (args.frames, args.repeats)
    print(f"Command: `python -m benchmarks.backbones {' '.join(argv if argv is not None else sys.argv[1:])}`")
    print(f"Machine: {platform.node()}, {os.cpu_count()} cores, torch {torch.__version__} "
          f"({torch.get_num_threads()} threads), {torch.backends.cpu.get_cpu_capability()}; "
          f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC")
    print(f"One synthetic roadblock of {frames} frames; m = {budget.m}, n = {budget.n}, {budget.stage1_epochs} + "
          f"{budget.stage2_epochs} epochs; step medians of {repeats} interleaved repeats\n")
    print("| backbone | prepare s | clap_paper s per roadblock | clap s per roadblock | stage 1 step ms, uncached / "
          "cached | stage 2 step ms, uncached / cached |")
    print("|---|---|---|---|---|---|")
    for name, model in _backbones().items():
        before = model.weights_hash()
        t0 = time.perf_counter()
        inputs = synthetic_roadblock(model, frames)
        prepare_s = time.perf_counter() - t0
        seconds = {}
        for method in ("clap_paper", "clap"):
            spec = METHODS[method]
            t0 = time.perf_counter()
            train_method(model, inputs, spec.settings(budget), spec.recipe)
            seconds[method] = time.perf_counter() - t0
        steps = time_steps(model, step_variants(model, inputs, dataclasses.replace(budget, batch_size=8)), repeats,
                           warmup=1)
        assert model.weights_hash() == before, f"{name}: the frozen weights changed"
        ms = {k: v["seconds"] * 1e3 for k, v in steps.items()}
        print(f"| {name} | {prepare_s:.2f} | {seconds['clap_paper']:.1f} | {seconds['clap']:.1f} | "
              f"{ms['stage 1, uncached']:.1f} / {ms['stage 1, prefix cached']:.1f} | "
              f"{ms['stage 2, uncached']:.1f} / {ms['stage 2, prefix cached']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
