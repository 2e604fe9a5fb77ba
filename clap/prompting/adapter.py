"""A roadblock's low-rank adapter: the frozen planner's attention projections moved by a low-rank update.

In every block, the attention's input projection (q, k, v) and its output projection each become

    W + scale * U D,    D: (rank, d_in), U: (d_out, rank),

while W itself stays frozen and unchanged (the backbone applies the update on the fly, so one planner in memory
serves every roadblock's adapter and the frozen run alike). U starts at zero, so training starts from the frozen
planner. Unlike a prompt, the update also changes how the visual rows attend to each other, so the prefix rows can
no longer be cached once per frame for every step: the adapter is a method of its own beside the prompts, to say how
much of the fine-tuning bound a prompt leaves (research/journal.md, issue 15). It is stored in a prompt set's file and
applied like one.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

TARGETS = ("qkv", "proj")  # the attention's input and output projections, in every block


@dataclass(frozen=True)
class LowRankAdapter:
    down: tuple[tuple[torch.Tensor, ...], ...]  # per block, per target: D (rank, d_in)
    up: tuple[tuple[torch.Tensor, ...], ...]  # per block, per target: U (d_out, rank)
    scale: float = 1.0

    def __post_init__(self) -> None:
        if len(self.down) != len(self.up) or any(len(d) != len(TARGETS) or len(u) != len(TARGETS)
                                                 for d, u in zip(self.down, self.up)):
            raise ValueError(f"an adapter holds, for every block, one (down, up) pair per target {TARGETS}")
        for d, u in zip(self.down, self.up):
            for t, (dt, ut) in enumerate(zip(d, u)):
                if dt.dim() != 2 or ut.dim() != 2 or ut.shape[1] != dt.shape[0]:
                    raise ValueError(f"adapter target {TARGETS[t]}: up (d_out, r) and down (r, d_in) must share r, "
                                     f"got {tuple(ut.shape)} and {tuple(dt.shape)}")

    @property
    def n_blocks(self) -> int:
        return len(self.down)

    @property
    def rank(self) -> int:
        return self.down[0][0].shape[0]

    def n_parameters(self) -> int:
        return sum(t.numel() for pair in (*self.down, *self.up) for t in pair)

    def deltas(self, block: int) -> tuple[torch.Tensor, ...]:
        """Block ``block``'s weight updates, one per target (each the shape of the weight it is added to)."""
        return tuple(self.scale * u @ d for d, u in zip(self.down[block], self.up[block]))

    def to(self, device: torch.device | str) -> "LowRankAdapter":
        return dataclasses.replace(self, down=tuple(tuple(t.to(device) for t in d) for d in self.down),
                                   up=tuple(tuple(t.to(device) for t in u) for u in self.up))

    def tensors(self) -> dict[str, torch.Tensor]:
        out = {}
        for k, (d, u) in enumerate(zip(self.down, self.up)):
            for name, dt, ut in zip(TARGETS, d, u):
                out[f"adapter.{k}.{name}.down"], out[f"adapter.{k}.{name}.up"] = dt, ut
        return out

    @classmethod
    def from_tensors(cls, tensors: dict[str, torch.Tensor], scale: float) -> "LowRankAdapter":
        blocks = sorted({int(key.split(".")[1]) for key in tensors if key.startswith("adapter.")})
        if blocks != list(range(len(blocks))):
            raise ValueError(f"adapter tensors name blocks {blocks}; expected 0..{len(blocks) - 1}")
        down = tuple(tuple(tensors[f"adapter.{k}.{t}.down"] for t in TARGETS) for k in blocks)
        up = tuple(tuple(tensors[f"adapter.{k}.{t}.up"] for t in TARGETS) for k in blocks)
        return cls(down, up, scale)
