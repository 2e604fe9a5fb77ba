"""A frame-conditioned prompt: the trained prompt plus a per-frame mixture of K basis prompts.

A constant prompt gives every frame the same rows at the prompt slot's input, so at block 0 the suffix reads the
same keys and values from it whatever the scene; on this planner that caps what a prompt can do even when it is
fitted to the very frames it is scored on (research/journal.md has the measurement). Here the rows become

    P(frame) = P + sum_k a_k(frame) B_k,   a(frame) = W z(frame),

with z the frame's standardised feature (clap/prompting/features.py; the shipped methods read the visual rows' mean
and the cameras' mean input rows, which no prompt can change). It is computed once per frame from the frame's own
inputs (and a stored P_A, for a stage-1 view), so it runs at deployment without labels. W starts at zero, so
training starts from the constant prompt (clap.train.stage2 trains W and the B_k). The mixture's tensors are stored
with the prompt set.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch

from clap.planner.backbone import Backbone, Embedded
from clap.prompting.features import read_feature


def mixed_prompt(base: torch.Tensor, weight: torch.Tensor, basis: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """(B, r, d) ``base`` (1, r, d) plus, per frame of the standardised features ``z`` (B, d_f), the basis prompts
    (K, r, d) weighted by ``z @ weight`` (B, K): a frame-conditioned prompt. Training and prediction share it."""
    return base + torch.einsum("bk,krd->brd", z @ weight, basis)


@dataclass(frozen=True)
class PromptMixture:
    weight: torch.Tensor  # (d_f, K): standardised feature -> mixture coefficients
    basis: torch.Tensor  # (K, r, d): the basis prompts, r = rows of the prompt they shift
    mean: torch.Tensor  # (d_f,) feature standardisation, from the training frames
    std: torch.Tensor  # (d_f,)
    layer: int = 0  # the block the visual mean or h(P_A) is read at (camera means are input rows)
    feature: str = "camera_columns"  # a registered frame feature (clap/prompting/features.py)
    prompt: torch.Tensor | None = None  # the P_A a stage-1 feature is read with (1, m, d)
    n_reserved: int = 0  # rows of P_B reserved (left out, positions kept) behind P_A when reading

    def to(self, device: torch.device | str) -> "PromptMixture":
        """The mixture with its tensors on ``device`` (where the backbone reads the frames)."""
        return dataclasses.replace(self, weight=self.weight.to(device), basis=self.basis.to(device),
                                   mean=self.mean.to(device), std=self.std.to(device),
                                   prompt=None if self.prompt is None else self.prompt.to(device))

    @property
    def k(self) -> int:
        return self.basis.shape[0]

    @torch.no_grad()
    def features(self, model: Backbone, emb: Embedded, cache: Any) -> torch.Tensor:
        """(B, d_f) the frames' feature: only the frames' own inputs and the stored P_A."""
        return read_feature(model, emb, cache, self.feature, self.layer, self.prompt, self.n_reserved)

    def prompt_rows(self, base: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """(B, r, d) the rows each frame gets: ``base`` (1, r, d) plus its mixture of the basis prompts."""
        return mixed_prompt(base, self.weight, self.basis, self._standardised(features))

    def coefficients(self, features: torch.Tensor) -> torch.Tensor:
        """(B, K) how much of each basis prompt each frame gets (the report draws them)."""
        return self._standardised(features) @ self.weight

    def _standardised(self, features: torch.Tensor) -> torch.Tensor:
        return (features.float() - self.mean) / self.std

    def tensors(self) -> dict[str, torch.Tensor]:
        out = {"mixture_weight": self.weight, "mixture_basis": self.basis, "mixture_mean": self.mean,
               "mixture_std": self.std, "mixture_layer": torch.tensor([self.layer]),
               "mixture_reserved": torch.tensor([self.n_reserved])}
        if self.prompt is not None:
            out["mixture_prompt"] = self.prompt.clone()  # may be P_A itself; safetensors refuses shared storage
        return out

    @classmethod
    def from_tensors(cls, feature: str, t: dict[str, torch.Tensor]) -> "PromptMixture":
        return cls(t["mixture_weight"], t["mixture_basis"], t["mixture_mean"], t["mixture_std"],
                   int(t["mixture_layer"][0]), feature, t.get("mixture_prompt"), int(t["mixture_reserved"][0]))
