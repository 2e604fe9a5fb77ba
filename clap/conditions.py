"""The shifts of appearance clap knows: the world renders its own rain and dusk, the editors make them from clear
frames, methods train on the kept edits and Table 3 evaluates on both. One list, read by every layer."""

from __future__ import annotations

from typing import Literal

Condition = Literal["rain", "dusk"]
CONDITIONS: tuple[Condition, ...] = ("rain", "dusk")
