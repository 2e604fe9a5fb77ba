"""World generation flow."""

from __future__ import annotations

from prefect import flow

from clap.sim.presets import WorldPreset
from tasks.world import generate


@flow(name="world", validate_parameters=False)
def world_flow(preset: WorldPreset, seed: int, out: str) -> str:
    return generate(preset, seed, out)
