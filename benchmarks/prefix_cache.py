"""Prompt-training speed: the prefix cache per step, one roadblock's `clap_paper` run, and seeds batched.

1. One training step (forward + backward w.r.t. the trained prompt; m = n = 50, batch 32) of the reference
   planner at >= 256 visual tokens, with the full sequence every step ("uncached") and with the prefix cache.
   Stage 1 trains P_A (P_B's rows reserved, left out); stage 2 trains P_B with P_A frozen, cached either with
   the visual prefix only or, as `stage2` does, together with the prefix. Medians of interleaved repeats, so a
   background load slows every variant alike; ratios are from the same run.
2. `train_method(..., "clap_paper")` with ClapSettings() (the paper's recipe: 50 + 100 epochs, m = n = 50) on
   a roadblock-sized input (80 frames, default PlannerConfig, random frozen weights), and three seeds run one
   after another vs `train_methods` (one batched forward per step for all three).

Goals (CLAP issue): cached step >= 3x faster than uncached at 256 visual tokens; one roadblock's clap_paper
run <= 20 s on 2 cores.

Usage: python -m benchmarks.prefix_cache [--repeats 15] [--frames 80] [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from datetime import datetime, timezone

STEP_CONFIG = dict(front_hw=(128, 320), side_hw=(64, 128))  # 160 + 3 * 32 = 256 visual tokens


def frozen_random_planner(cfg, seed: int = 0):
    """Every matrix random (the trained planner's zero-initialised head would hide gradient paths), frozen as
    the factory freezes a stored one."""
    import torch

    from clap.planner.reference import ReferencePlanner

    torch.manual_seed(seed)
    model = ReferencePlanner(cfg)
    for p in model.parameters():
        if p.dim() > 1:
            torch.nn.init.normal_(p, std=0.05)
        p.requires_grad_(False)
    return model.eval()


def synthetic_roadblock(model, n_frames: int, seed: int = 1):
    """A roadblock's worth of random frames, ~40% challenging with three fine labels, prepared (embedded and
    prefix-cached) as a prompt job prepares real ones."""
    import torch

    from clap.planner.data import PlannerData
    from clap.train.batching import prepare

    cameras, g = model.cameras, torch.Generator().manual_seed(seed)
    ego = torch.rand(n_frames, 4, generator=g) * torch.tensor([10.0, 1.0, 1.0, 1.0])
    future = torch.zeros(n_frames, 8, 3)
    future[..., 0] = ego[:, :1] * 0.5 * torch.arange(1, 9)
    challenging = torch.rand(n_frames, generator=g) < 0.4
    future[challenging, :, 0] *= 0.3  # challenging frames brake
    data = PlannerData(
        tokens=[f"t{i}" for i in range(n_frames)], roadblock_ids=["rb"] * n_frames,
        front=torch.randint(0, 255, (n_frames, 3, *cameras.front_hw), generator=g, dtype=torch.uint8),
        side=torch.randint(0, 255, (n_frames, 3, 3, *cameras.side_hw), generator=g, dtype=torch.uint8),
        command=torch.randint(0, 4, (n_frames,), generator=g), ego=ego,
        history=torch.rand(n_frames, 4, 3, generator=g), future=future)
    labels = torch.randint(0, 3, (n_frames,), generator=g)
    return prepare(model, model.inputs(data, range(n_frames)), future, challenging, labels)


def step_timings(repeats: int, n_frames: int) -> tuple[int, dict[str, float]]:
    """Median seconds of one step per variant, at STEP_CONFIG's visual token count."""
    from benchmarks.steps import step_variants, time_steps
    from clap.methods.settings import ClapSettings
    from clap.planner.reference import PlannerConfig

    cfg = PlannerConfig(**STEP_CONFIG)
    model = frozen_random_planner(cfg)
    inputs = synthetic_roadblock(model, n_frames)
    timings = time_steps(model, step_variants(model, inputs, ClapSettings()), repeats)
    return cfg.n_visual, {name: t["seconds"] for name, t in timings.items()}


def run_timings(n_frames: int, quick: bool) -> dict[str, float]:
    import torch

    from clap.methods.settings import ClapSettings
    from clap.planner.reference import PlannerConfig
    from clap.train.recipes import train_method, train_methods

    model = frozen_random_planner(PlannerConfig())
    inputs = synthetic_roadblock(model, n_frames)
    base = ClapSettings(stage1_epochs=5, stage2_epochs=10) if quick else ClapSettings()
    # the first optimiser step of a process imports torch._dynamo (about a second); a pipeline pays it once
    t0 = time.perf_counter()
    train_method(model, inputs, dataclasses.replace(base, stage1_epochs=1, stage2_epochs=1), "clap_paper")
    warmup = time.perf_counter() - t0
    seeds = [dataclasses.replace(base, seed=s) for s in (0, 1, 2)]
    sequential, seconds = [], []
    for s in seeds:
        t0 = time.perf_counter()
        sequential.append(train_method(model, inputs, s, "clap_paper"))
        seconds.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    batched = train_methods(model, inputs, seeds, "clap_paper")
    batched_seconds = time.perf_counter() - t0
    max_diff = max((a - b).abs().max().item() for x, y in zip(sequential, batched) for a, b in zip(x.prompts, y.prompts))
    return {"warm-up (1 + 1 epochs, first in process)": warmup, "clap_paper, seed 0": seconds[0],
            "clap_paper, 3 seeds sequential": sum(seconds), "clap_paper, 3 seeds batched": batched_seconds,
            "max |prompt| difference batched vs sequential": max_diff, "threads": torch.get_num_threads()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--frames", type=int, default=80)
    parser.add_argument("--quick", action="store_true", help="5 + 10 epochs instead of the paper's 50 + 100, "
                                                             "3 repeats, 24 frames: checks the benchmark runs")
    args = parser.parse_args(argv)
    if args.quick:
        args.repeats, args.frames = min(args.repeats, 3), min(args.frames, 24)

    load_before = os.getloadavg()[0]
    n_visual, steps = step_timings(args.repeats, args.frames)
    runs = run_timings(args.frames, args.quick)
    load_after = os.getloadavg()[0]

    print(f"Command: `{' '.join(['python -m benchmarks.prefix_cache', *(argv if argv is not None else sys.argv[1:])])}`")
    print(f"Machine: {platform.node()}, {os.cpu_count()} cores, torch {runs['threads']} threads; "
          f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC; 1-min load average {load_before:.1f} before, "
          f"{load_after:.1f} after")
    print(f"\nOne step (forward + backward w.r.t. the trained prompt), PlannerConfig({STEP_CONFIG}): "
          f"n_visual = {n_visual}; m = n = 50, batch 32; median of {args.repeats} interleaved repeats")
    print("\n| step | ms | speed-up vs uncached |\n|---|---|---|")
    for name, sec in steps.items():
        uncached = steps[name.split(",")[0] + ", uncached"]
        print(f"| {name} | {sec * 1e3:.1f} | {uncached / sec:.2f}x |")
    epochs = "5 + 10 epochs (--quick)" if args.quick else "ClapSettings(): 50 + 100 epochs"
    print(f"\nWhole runs, {epochs}, m = n = 50, {args.frames} frames, default PlannerConfig")
    print("\n| run | s |\n|---|---|")
    for name in ("warm-up (1 + 1 epochs, first in process)", "clap_paper, seed 0", "clap_paper, 3 seeds sequential",
                 "clap_paper, 3 seeds batched"):
        print(f"| {name} | {runs[name]:.2f} |")
    print(f"\nBatched vs sequential: {runs['clap_paper, 3 seeds sequential'] / runs['clap_paper, 3 seeds batched']:.2f}x; "
          f"max |prompt difference| {runs['max |prompt| difference batched vs sequential']:.1e}")
    best_cached = steps["stage 2, prefix + P_A cached"]
    print(f"Goals: cached step >= 3x: stage 1 {steps['stage 1, uncached'] / steps['stage 1, prefix cached']:.2f}x, "
          f"stage 2 {steps['stage 2, uncached'] / best_cached:.2f}x; "
          f"clap_paper run <= 20 s: {runs['clap_paper, seed 0']:.1f} s")


if __name__ == "__main__":
    main()
