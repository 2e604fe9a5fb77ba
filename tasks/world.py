"""Prefect task: generate (or reuse) the synthetic world."""

from __future__ import annotations

from pathlib import Path

from prefect import task

from clap.hashing import stable_hash
from clap.sim.ensure import MARKER, ensure_world, world_key
from clap.sim.presets import WorldPreset
from clap.version import code_version


def _code() -> str:
    # this module and everything it imports, found from the import graph (clap/version.py)
    return code_version(__name__)


def world_cache_key(context, parameters) -> str | None:
    """Generation key x the resolved folder x what its marker says now: a replaced world misses. A folder without
    a marker (never generated, or deleted since) has no key, so no earlier run's result stands in for it: the key a
    first run computed before it generated was that same "no marker" key."""
    out = Path(parameters["out"]).resolve()
    marker = out / MARKER
    if not marker.exists():
        return None
    return "world-" + stable_hash(world_key(parameters["preset"], parameters["seed"], _code()),
                                  str(out), marker.read_text(), length=32)


@task(cache_key_fn=world_cache_key, persist_result=True, retries=1, retry_delay_seconds=2)
def generate(preset: WorldPreset, seed: int, out: str) -> str:
    # the folder's own marker makes this idempotent even when Prefect's result store is gone
    return str(ensure_world(preset, seed, out, _code()))


# not cached by Prefect: the world folder's weather marker says what is complete for this code, so a rerun writes
# nothing and an interrupted one finishes only what is missing (clap/sim/weather.py)
@task(retries=1, retry_delay_seconds=2)
def render_world_weather(world: str, conditions: tuple[str, ...], splits: tuple[str, ...]) -> int:
    from clap.sim.weather import render_weather

    return render_weather(world, conditions, splits, show_progress=False).written
