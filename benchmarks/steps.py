"""One training step of stage 1 and of stage 2 on any backbone, with and without the prefix cache: what the
prefix-cache, backbone and GPU benchmarks time (medians of interleaved repeats, so a background load slows every
variant alike)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch

from clap.methods.settings import ClapSettings
from clap.planner.backbone import Capability
from clap.train.batching import Config, RoadblockInputs, init_prompt
from clap.train.stage1 import random_directions, supcon_step
from clap.train.stage2 import Stage2Config, stage2_state, stage2_step


def synchronise(model) -> None:
    device = next(model.parameters()).device
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def step_variants(model, inputs: RoadblockInputs, settings: ClapSettings) -> dict[str, Callable[[], None]]:
    """Named zero-argument steps (forward + backward w.r.t. the trained prompt) of one batch of ``inputs``."""
    config = Config.of(settings)
    p_a = init_prompt(settings.m, model, config)
    p_b = init_prompt(settings.n, model, config)
    idx = [torch.randperm(len(inputs), generator=config.generator)[:settings.batch_size]]
    d_star = random_directions(settings.k_dirs, model.d_model, config.generator, inputs.future.device)
    stage2 = [Stage2Config(config, p_b, p_a.detach(), d_star, settings.lambda_dir, settings.lambda_reg)]
    prefix_only, _ = stage2_state(model, inputs, stage2, cache_p_a=False)
    states = {"prefix cached": prefix_only}
    if Capability.PREFIX_EXTENSION in model.capabilities:
        states["prefix + P_A cached"], _ = stage2_state(model, inputs, stage2, cache_p_a=True)

    def stage1(use_cache):
        p_a.grad = None
        supcon_step(model, inputs, [p_a], [config], idx, use_cache=use_cache)[0].backward()

    def stage2_(state, use_cache):
        p_b.grad = None
        stage2_step(model, inputs, state, stage2, idx, use_cache=use_cache)[0].total.backward()

    variants = {"stage 1, uncached": lambda: stage1(False), "stage 1, prefix cached": lambda: stage1(True),
                "stage 2, uncached": lambda: stage2_(prefix_only, False)}
    variants.update({f"stage 2, {name}": (lambda s=state: stage2_(s, True)) for name, state in states.items()})
    return variants


def time_steps(model, variants: dict[str, Callable[[], None]], repeats: int, warmup: int = 2,
               memory: bool = False) -> dict[str, dict[str, float]]:
    """{variant: {"seconds": median, "peak_gib": peak CUDA memory of one step (with ``memory``)}}."""
    times: dict[str, list[float]] = {name: [] for name in variants}
    peaks: dict[str, float] = {}
    for round_ in range(repeats + warmup):
        for name, step in variants.items():  # interleaved
            if memory:
                torch.cuda.reset_peak_memory_stats()
            synchronise(model)
            t0 = time.perf_counter()
            step()
            synchronise(model)
            if round_ >= warmup:  # the first rounds warm the allocator and kernels
                times[name].append(time.perf_counter() - t0)
            if memory:
                peaks[name] = max(peaks.get(name, 0.0), torch.cuda.max_memory_allocated() / 2**30)
    return {name: {"seconds": statistics.median(ts), **({"peak_gib": peaks[name]} if memory else {})}
            for name, ts in times.items()}
