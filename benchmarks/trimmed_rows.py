"""What trimming the last block's rows saves in prompt training, and that it changes no bit of the result.

The reference planner's last block computes only the rows read from it (from a whole query block of the attention
kernel; clap/planner/reference.py). This times, on the demo's planner shapes (the shipped PlannerConfig, random
frozen weights, a roadblock of synthetic frames, `clap`'s settings with the demo's 20 + 40 epochs):

1. one step of stage 1 (SupCon on h(P_A)) and of stage 2 (the 100-row prompt `clap` trains), trimmed and with every
   row computed, medians of interleaved repeats;
2. whole `clap` training runs each way, alternated, whose prompts, mixture and losses must be bitwise equal.

Usage: python -m benchmarks.trimmed_rows [--repeats 15] [--frames 80] [--rounds 3] [--threads 1]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import sys
import time
from contextlib import contextmanager
from datetime import datetime, timezone


@contextmanager
def untrimmed():
    """Every row of every block computed (the forward before the trimming)."""
    from clap.planner import reference

    trim = reference._trim_start
    reference._trim_start = lambda first_needed, rows: 0
    try:
        yield
    finally:
        reference._trim_start = trim


def _settings():
    from clap.methods.registry import method
    from clap.methods.settings import ClapSettings

    return method("clap").settings(ClapSettings(stage1_epochs=20, stage2_epochs=40))


def step_timings(model, inputs, repeats: int) -> dict[str, float]:
    import torch

    from benchmarks.steps import time_steps
    from clap.train.batching import Config, init_prompt
    from clap.train.stage1 import supcon_step
    from clap.train.stage2 import Stage2Config, stage2_state, stage2_step

    settings = _settings()
    config = Config.of(settings)
    p_a = init_prompt(settings.m, model, config)
    both = init_prompt(settings.m + settings.n, model, config)
    idx = [torch.randperm(len(inputs), generator=config.generator)[:settings.batch_size]]
    plain = dataclasses.replace(settings, mixture=None)  # the step's rows as clap's, without the mixture's features
    stage2 = [Stage2Config(Config.of(plain), both, lambda_reg=plain.lambda_reg)]
    state, _ = stage2_state(model, inputs, stage2)

    def stage1():
        p_a.grad = None
        supcon_step(model, inputs, [p_a], [config], idx)[0].backward()

    def stage2_():
        both.grad = None
        stage2_step(model, inputs, state, stage2, idx)[0].total.backward()

    def each_way(name, step):
        def trimmed_step():
            step()

        def full_step():
            with untrimmed():
                step()
        return {f"{name}, trimmed": trimmed_step, f"{name}, every row": full_step}

    variants = {**each_way("stage 1", stage1), **each_way("stage 2", stage2_)}
    return {name: t["seconds"] for name, t in time_steps(model, variants, repeats).items()}


def run_timings(model, inputs, rounds: int) -> tuple[list[float], list[float], bool]:
    """Seconds of each whole `clap` run every row and trimmed, alternated ``rounds`` times (drift hits both), and
    whether the two ways gave bitwise the same prompts, mixture and losses."""
    import torch

    from clap.methods.registry import method
    from clap.train.recipes import train_method

    recipe = method("clap").recipe
    seconds: dict[str, list[float]] = {"every row": [], "trimmed": []}
    results = {}
    for _ in range(rounds):
        for name in seconds:
            t0 = time.perf_counter()
            if name == "every row":
                with untrimmed():
                    results[name] = train_method(model, inputs, _settings(), recipe)
            else:
                results[name] = train_method(model, inputs, _settings(), recipe)
            seconds[name].append(time.perf_counter() - t0)
    a, b = results["every row"], results["trimmed"]
    same = (all(torch.equal(x, y) for x, y in zip(a.prompts, b.prompts)) and a.losses == b.losses
            and all(torch.equal(getattr(a.mixture, f), getattr(b.mixture, f)) for f in ("weight", "basis")))
    return seconds["every row"], seconds["trimmed"], same


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--frames", type=int, default=80)
    parser.add_argument("--rounds", type=int, default=3, help="whole runs each way, alternated")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: as a prompt-job worker runs)")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    from benchmarks.prefix_cache import frozen_random_planner, synthetic_roadblock
    from clap.planner.reference import PlannerConfig

    model = frozen_random_planner(PlannerConfig())
    inputs = synthetic_roadblock(model, args.frames)
    steps = step_timings(model, inputs, args.repeats)
    full_runs, trimmed_runs, same = run_timings(model, inputs, args.rounds)
    print(f"Command: `{' '.join(['python -m benchmarks.trimmed_rows', *(argv if argv is not None else sys.argv[1:])])}`")
    print(f"Machine: {platform.node()}, {os.cpu_count()} cores, torch {torch.get_num_threads()} threads; "
          f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC")
    print(f"\nOne step of `clap` (batch 8, m = n = 50), median of {args.repeats} interleaved repeats\n")
    print("| step | every row, ms | trimmed, ms | speed-up |\n|---|---|---|---|")
    for stage in ("stage 1", "stage 2"):
        full, trimmed = steps[f"{stage}, every row"], steps[f"{stage}, trimmed"]
        print(f"| {stage} | {full * 1e3:.1f} | {trimmed * 1e3:.1f} | {full / trimmed:.2f}x |")
    full, trimmed = statistics.median(full_runs), statistics.median(trimmed_runs)
    print(f"\nOne `clap` run, 20 + 40 epochs, {args.frames} frames, median of {args.rounds} alternated: every row "
          f"{full:.2f} s, trimmed {trimmed:.2f} s ({full / trimmed:.2f}x); prompts, mixture and losses bitwise "
          f"equal: {same}")
    if not same:
        raise SystemExit("the trimmed run differs from the full one")


if __name__ == "__main__":
    main()
