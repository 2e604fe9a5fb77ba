"""The image-editor Protocol every editor implements (classical, Qwen-Image-Edit, the fakes in tests)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from clap.augment.presets import Preset


@runtime_checkable
class ImageEditor(Protocol):
    """Edits the cameras of one timestamp into one condition.

    ``edit`` takes BGR uint8 images (H, W, 3) as OpenCV decodes them, one per camera, all under one preset, with one
    generator seed per image, and returns images of the same sizes in the same order.
    """

    @property
    def name(self) -> str:
        """The editor's kind: ``classical``, ``qwen``, ``fake``."""

    @property
    def model(self) -> str:
        """What produced the pixels: a model folder's weights digest, or the classical code's version."""

    @property
    def reads_instructions(self) -> bool:
        """Whether ``prompts/augment.yaml`` steers it (then its hash is part of every cache key of its edits)."""

    @property
    def instructions_digest(self) -> str | None:
        """The instruction file's digest when ``reads_instructions`` (recorded beside every edit), else None."""

    def fingerprint(self) -> str:
        """Everything besides the preset that decides the output (settings, model, prompt hash when used)."""

    def edit(self, images: Sequence[np.ndarray], preset: Preset, seeds: Sequence[int]) -> list[np.ndarray]:
        ...
