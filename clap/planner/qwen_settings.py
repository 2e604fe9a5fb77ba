"""The records that say how a Qwen-VL planner is built and trained: the input template and the decoder's training
settings. A refresh.yaml holds them, so reading a config must not load the model's libraries (transformers takes
seconds to import); clap.planner.qwen_planner uses them."""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass
from typing import Literal

from clap.errors import ClapError
from clap.planner.data import CameraSizes

DTYPES = ("bfloat16", "float32")  # the VLM's weights (clap.planner.qwen_planner maps them to torch's)


@dataclass(frozen=True, slots=True)
class QwenTemplate:
    """How a frame becomes tokens and pixels; recorded in the planners row, so a load rebuilds the same inputs."""

    # camera sizes in pixels; None: sized from the model's patch x merge when the decoder is trained (``resolved``)
    front_hw: tuple[int, int] | None = None
    side_hw: tuple[int, int] | None = None
    system: str = "You drive the ego vehicle. Plan its path for the next 4 seconds."
    # text after the slot, padded to this many tokens (the notice included); None: sized when the decoder is trained,
    # from the longest text of the pretraining frames with the longest notice
    suffix_tokens: int | None = None
    n_queries: int = 8

    def __post_init__(self) -> None:
        if (self.suffix_tokens is not None and self.suffix_tokens < 1) or self.n_queries < 1:
            raise ClapError("the template needs suffix_tokens >= 1 (or None) and n_queries >= 1")

    def resolved(self, unit: int) -> "QwenTemplate":
        """The template with its camera sizes filled in from the vision tower's ``unit`` (patch x merge) pixels, and
        checked to be multiples of it (the processor would resize anything else)."""
        front = tuple(self.front_hw) if self.front_hw is not None else (8 * unit, 16 * unit)
        side = tuple(self.side_hw) if self.side_hw is not None else (4 * unit, 8 * unit)
        for name, (h, w) in (("front", front), ("side", side)):
            if h % unit or w % unit:
                raise ClapError(f"the {name} camera size {h}x{w} is not a multiple of this model's {unit}-pixel "
                                f"patch x merge; its image processor would resize it (use e.g. {8 * unit}x{16 * unit})")
        return dataclasses.replace(self, front_hw=front, side_hw=side)

    @property
    def cameras(self) -> CameraSizes:
        if self.front_hw is None or self.side_hw is None:
            raise ClapError("the template's camera sizes are not set yet (the decoder's training sets them)")
        return CameraSizes(tuple(self.front_hw), tuple(self.side_hw))

    def to_dict(self) -> dict:
        return asdict(self)



@dataclass(frozen=True, slots=True)
class QwenPlannerSettings:
    template: QwenTemplate = QwenTemplate()
    decoder_hidden: int = 256  # 0: one linear map from the query rows
    epochs: int = 30
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.01
    heading_weight: float = 0.5
    seed: int = 0
    dtype: Literal["float32", "bfloat16"] = "float32"  # the VLM's weights; the decoder stays float32
    feature_batch: int = 16  # frames per forward of the frozen VLM when reading features

    def __post_init__(self) -> None:
        if self.dtype not in DTYPES:
            raise ClapError(f"dtype must be one of {sorted(DTYPES)}, got {self.dtype!r}")
        if self.decoder_hidden < 0 or self.epochs < 0 or self.batch_size < 1 or self.feature_batch < 1:
            raise ClapError("decoder_hidden, epochs >= 0 and batch_size, feature_batch >= 1 are required")
