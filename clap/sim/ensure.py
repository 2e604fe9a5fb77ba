"""Idempotent world generation: a world folder records the key it was made from."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

from clap.errors import ClapError
from clap.hashing import stable_hash
from clap.navsim.writer import atomic_write_bytes
from clap.sim.presets import WorldPreset
from clap.sim.world import WorldSummary, generate_world

MARKER = "world.json"


def world_key(preset: WorldPreset, seed: int, code: str) -> str:
    return stable_hash(dataclasses.asdict(preset), seed, code, length=24)


def ensure_world(preset: WorldPreset, seed: int, out: str | Path, code: str, show_progress: bool | None = None) -> Path:
    """Generate the world into ``out`` unless it already holds exactly this world; returns the folder."""
    root = Path(out).resolve()
    key = world_key(preset, seed, code)
    marker = root / MARKER
    if marker.exists():
        if json.loads(marker.read_text()).get("key") == key:
            return root
        if not (root / "navsim_logs").exists():
            raise ClapError(f"{root} has a {MARKER} but no navsim_logs/; remove the folder")
    if root.exists() and any(root.iterdir()):
        if not marker.exists():
            raise ClapError(f"{root} is not empty and holds no generated world; choose another --workdir")
        shutil.rmtree(root)  # a world of another preset, seed or code version: regenerate whole
    summary = generate_world(preset, seed, root, show_progress=show_progress)
    record_world(summary, preset, key)
    return root


def record_world(summary: WorldSummary, preset: WorldPreset, key: str | None = None) -> Path:
    """Write the folder's world.json: what it was generated from (clap.sim.weather re-simulates it from the preset
    and seed) and, from ensure_world, the key that makes it reusable (a world recorded without one is regenerated
    by ensure_world rather than trusted)."""
    marker = summary.root / MARKER
    atomic_write_bytes(marker, json.dumps({"key": key, "preset": dataclasses.asdict(preset), "seed": summary.seed,
                                           "frames": summary.frames,
                                           "pretrain_challenging_share": summary.challenging_share}, indent=1).encode())
    return marker
