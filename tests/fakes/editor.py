"""Editors for tests: an honest appearance change that counts its calls, and a dishonest one that moves the scene.

They live with the tests, not in clap/: no command, config or spec can name them. A test hands one to
``clap.augment.stage.augment_frames`` directly.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from clap.augment.presets import Preset
from clap.hashing import stable_hash


@dataclass
class FakeEditor:
    """Darkens (rain) or warms (dusk) an image by the preset's numbers, plus seeded noise; counts timestamps edited.

    ``reads_prompts`` makes it behave like an instruction-following editor: the prompt digest it is given joins its
    fingerprint, as the Qwen editor's does.
    """

    instructions_digest: str | None = None
    calls: int = 0
    images: int = 0
    name: str = "fake"
    model: str = "fake-1"
    log: list = field(default_factory=list)

    @property
    def reads_instructions(self) -> bool:
        return self.instructions_digest is not None

    def fingerprint(self) -> str:
        return stable_hash(self.name, self.model, self.instructions_digest, length=16)

    def edit(self, images: Sequence[np.ndarray], preset: Preset, seeds: Sequence[int]) -> list[np.ndarray]:
        if len(images) != len(seeds):
            raise ValueError(f"{len(images)} images but {len(seeds)} seeds")
        self.calls += 1
        self.images += len(images)
        self.log.append(preset)
        out = []
        for img, seed in zip(images, seeds):
            rng = np.random.default_rng(seed)
            scale = 0.8 if preset.condition == "rain" else 0.7
            edited = img.astype(np.float32) * scale + rng.normal(0, 1.0, img.shape)
            if preset.condition == "dusk":
                edited[..., 2] += 20  # warmer (BGR: red is the last channel)
            out.append(np.clip(edited, 0, 255).astype(np.uint8))
        return out


@dataclass
class ShiftingEditor(FakeEditor):
    """Moves the whole image ``shift_px`` to the right: geometry the gate must refuse. With ``honest_after`` set,
    attempts from that index on are honest (a retry that succeeds)."""

    shift_px: int = 8
    honest_after: int | None = None
    name: str = "shifting"

    def edit(self, images: Sequence[np.ndarray], preset: Preset, seeds: Sequence[int]) -> list[np.ndarray]:
        out = super().edit(images, preset, seeds)
        if self.honest_after is not None and self.calls > self.honest_after:
            return out
        moved = []
        for img in out:
            h, w = img.shape[:2]
            m = np.float32([[1, 0, self.shift_px * w / 128], [0, 1, 0]])
            moved.append(cv2.warpAffine(img, m, (w, h), borderMode=cv2.BORDER_REPLICATE))
        return moved
