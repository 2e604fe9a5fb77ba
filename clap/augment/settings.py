"""The settings of one augmentation run: which conditions, how presets are drawn, the gate, the output."""

from __future__ import annotations

from dataclasses import dataclass, field

from clap.augment.geometry_gate import GeometryGateSettings
from clap.augment.presets import CONDITIONS
from clap.errors import ClapError

# the cameras the paper edits (appendix B) and the planner reads; NAVSIM's other four are left as recorded
EDITED_CAMERAS = ("cam_f0", "cam_l0", "cam_r0", "cam_b0")


@dataclass(frozen=True, slots=True)
class AugmentSettings:
    conditions: tuple[str, ...] = CONDITIONS
    seed: int = 0  # presets are drawn from (seed, condition, token, attempt)
    # an edit that fails the gate is tried again with a fresh preset this many times, then recorded as rejected
    retries: int = 1
    jpeg_quality: int = 95
    gate: GeometryGateSettings = field(default_factory=GeometryGateSettings)

    def __post_init__(self) -> None:
        unknown = [c for c in self.conditions if c not in CONDITIONS]
        if unknown or not self.conditions:
            raise ClapError(f"conditions {list(self.conditions)}: expected some of {', '.join(CONDITIONS)}")
        if len(set(self.conditions)) != len(self.conditions):
            raise ClapError(f"conditions {list(self.conditions)} name one twice")
        if self.retries < 0:
            raise ClapError(f"retries must be >= 0, got {self.retries}")
        if not 50 <= self.jpeg_quality <= 100:
            raise ClapError(f"jpeg_quality must lie in 50..100, got {self.jpeg_quality}")
