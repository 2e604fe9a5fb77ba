"""Prefect task: generate (or reuse) the synthetic world."""

from __future__ import annotations

from prefect import task

from clap.hashing import stable_hash
from clap.sim.ensure import ensure_world
from clap.sim.presets import WorldPreset
from clap.version import code_version

WORLD_CODE = ("clap.sim", "clap.navsim.writer")


def world_cache_key(context, parameters) -> str:
    import dataclasses

    return "world-" + stable_hash(dataclasses.asdict(parameters["preset"]), parameters["seed"], parameters["out"],
                                  code_version(*WORLD_CODE), length=32)


@task(cache_key_fn=world_cache_key, persist_result=True, retries=1, retry_delay_seconds=2)
def generate(preset: WorldPreset, seed: int, out: str) -> str:
    # the folder's own marker makes this idempotent even when Prefect's result store is gone
    return str(ensure_world(preset, seed, out, code_version(*WORLD_CODE)))
