"""A per-frame application rule: apply a roadblock's prompts only where the frame looks like its challenging scene.

At deployment a vehicle has no labels, so the rule reads only the frame's own inputs through the frozen backbone
(for the shipped gate, h(P_A) with the roadblock's stored P_A; clap/prompting/features.py), and its parameters are
stored with the prompt set. It is a logistic regression on standardised features (fitted by
clap.train.gate.fit_gate on the roadblock's training frames); a frame is accepted when p(challenging) exceeds the
gate's threshold.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch

from clap.planner.backbone import Backbone, Embedded
from clap.prompting.features import read_feature


@dataclass(frozen=True)
class Gate:
    feature: str  # a registered frame feature (clap/prompting/features.py): "stage1_suffix" for the shipped gate
    weight: torch.Tensor  # (d,)
    bias: torch.Tensor  # ()
    mean: torch.Tensor  # (d,)
    std: torch.Tensor  # (d,)
    layer: int = 0
    prompt: torch.Tensor | None = None  # the P_A a stage-1 feature is read with (1, m, d)
    n_reserved: int = 0  # rows of P_B reserved (left out, positions kept) behind P_A when reading
    threshold: float = 0.5  # accept a frame when p(challenging) exceeds it

    def to(self, device: torch.device | str) -> "Gate":
        """The gate with its tensors on ``device`` (where the backbone reads the frames)."""
        return dataclasses.replace(self, weight=self.weight.to(device), bias=self.bias.to(device),
                                   mean=self.mean.to(device), std=self.std.to(device),
                                   prompt=None if self.prompt is None else self.prompt.to(device))

    def probability(self, features: torch.Tensor) -> torch.Tensor:
        z = (features.float() - self.mean) / self.std
        return torch.sigmoid(z @ self.weight + self.bias)

    def accept(self, features: torch.Tensor) -> torch.Tensor:
        return self.probability(features) > self.threshold

    def tensors(self) -> dict[str, torch.Tensor]:
        out = {"gate_weight": self.weight, "gate_bias": self.bias.reshape(1), "gate_mean": self.mean,
               "gate_std": self.std, "gate_layer": torch.tensor([self.layer]),
               "gate_reserved": torch.tensor([self.n_reserved]),
               "gate_threshold": torch.tensor([self.threshold], dtype=torch.float64)}
        if self.prompt is not None:
            out["gate_prompt"] = self.prompt.clone()  # may be P_A itself; safetensors refuses shared storage
        return out

    @classmethod
    def from_tensors(cls, feature: str, t: dict[str, torch.Tensor]) -> "Gate":
        return cls(feature, t["gate_weight"], t["gate_bias"].reshape(()), t["gate_mean"], t["gate_std"],
                   int(t["gate_layer"][0]), t.get("gate_prompt"), int(t["gate_reserved"][0]),
                   float(t["gate_threshold"][0]))

    @torch.no_grad()
    def features(self, model: Backbone, emb: Embedded, cache: Any = None) -> torch.Tensor:
        """(B, d) the gate's input for frames embedded as ``emb``: only the frame's inputs and the stored P_A."""
        return read_feature(model, emb, cache, self.feature, self.layer, self.prompt, self.n_reserved)
