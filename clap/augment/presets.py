"""Condition presets: the parameters of one rain or dusk edit, drawn per timestamp.

A preset is drawn from (seed, condition, frame token), so the four cameras of one
timestamp share it, a rerun draws the same one, and a retry after a failed gate
draws another (``attempt``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from types import MappingProxyType
from typing import Mapping

import numpy as np

from clap.conditions import CONDITIONS, Condition
from clap.errors import ClapError
from clap.hashing import stable_hash


@dataclass(frozen=True, slots=True)
class Preset:
    """One draw of a condition's parameters; ``seed`` seeds an editor's randomness (streak positions, diffusion
    noise) for this timestamp and attempt."""

    condition: Condition
    params: Mapping[str, float]
    seed: int

    def to_json(self) -> str:
        return json.dumps({"condition": self.condition, "params": dict(self.params), "seed": self.seed},
                          sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "Preset":
        d = json.loads(text)
        return cls(d["condition"], MappingProxyType({k: float(v) for k, v in d["params"].items()}), int(d["seed"]))

    def image_seeds(self, n: int) -> list[int]:
        """One generator seed per image of the timestamp (each camera's own noise, all from this preset)."""
        return [int(s) for s in np.random.SeedSequence([self.seed, 7]).generate_state(n, dtype=np.uint32)]


# The ranges each parameter is drawn from (uniform). Rain: how much of the image the streaks cover, their angle from
# vertical, length as a share of the image height, how far the road darkens, the veil of spray and fog, and how
# strong the road's reflections are. Dusk: the gamma that darkens mid-tones, the light level left, the sky tint's
# warmth (0 = grey-blue, 1 = orange), and the strength of the lamps' glow.
RANGES: Mapping[Condition, Mapping[str, tuple[float, float]]] = MappingProxyType({
    "rain": MappingProxyType({"intensity": (0.45, 1.0), "streak_angle_deg": (-18.0, 18.0),
                              "streak_length": (0.06, 0.14), "road_darkening": (0.25, 0.45),
                              "fog": (0.12, 0.3), "reflection": (0.2, 0.5)}),
    "dusk": MappingProxyType({"gamma": (1.6, 2.4), "light": (0.35, 0.6), "sky_warmth": (0.4, 1.0),
                              "glow": (0.5, 1.0)}),
})


def draw_preset(condition: str, token: str, seed: int, attempt: int = 0) -> Preset:
    """The preset of frame ``token`` in ``condition``: the same for every camera of that timestamp."""
    if condition not in RANGES:
        raise ClapError(f"unknown condition {condition!r}; expected one of {', '.join(CONDITIONS)}")
    digest = int(stable_hash(condition, token, seed, attempt, length=16), 16)
    rng = np.random.default_rng(digest)
    params = {name: float(rng.uniform(lo, hi)) for name, (lo, hi) in RANGES[condition].items()}
    return Preset(condition, MappingProxyType(params), int(rng.integers(0, 2**31 - 1)))  # type: ignore[arg-type]
