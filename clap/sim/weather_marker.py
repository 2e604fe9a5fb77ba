"""The record of which weather images of a world are whole and current: ``<world>/weather.json``.

A weather image on disk proves only that it is whole (every write is atomic), not that the code of today drew it
for this world. The marker names the world (preset and seed) and the version of the code that draws a frame, and
for each condition/split pair whether that code has started or finished writing it. A marker for another world or
code version counts as no marker at all, so stale images are drawn again rather than trusted; a pair the current
code started and did not finish keeps the files it wrote and fills in the rest.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

from clap.errors import ClapError
from clap.navsim.writer import atomic_write_bytes
from clap.sim.presets import WorldPreset

MARKER = "weather.json"
STARTED, DONE = "started", "done"


@dataclass(frozen=True, slots=True)
class WeatherKey:
    preset: dict  # dataclasses.asdict(WorldPreset), as JSON stores it
    seed: int
    code: str  # code version of what draws a frame (clap.sim.world's closure)

    @classmethod
    def of(cls, preset: WorldPreset, seed: int, code: str) -> "WeatherKey":
        return cls(json.loads(json.dumps(dataclasses.asdict(preset))), int(seed), code)


def pair(condition: str, split: str) -> str:
    return f"{condition}/{split}"


def read(root: str | Path, key: WeatherKey) -> dict[str, str]:
    """The pairs the marker records for ``key`` (pair -> STARTED or DONE); empty when it records another key."""
    path = Path(root) / MARKER
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
        recorded = WeatherKey(data["preset"], data["seed"], data["code"])
        pairs = dict(data["pairs"])
    except (ValueError, KeyError, TypeError) as e:
        raise ClapError(f"{path} is not a weather marker ({e}); remove it to render the weather again") from None
    return pairs if recorded == key else {}


def write(root: str | Path, key: WeatherKey, pairs: dict[str, str]) -> None:
    data = {**dataclasses.asdict(key), "pairs": dict(sorted(pairs.items()))}
    atomic_write_bytes(Path(root) / MARKER, json.dumps(data, indent=1).encode())
