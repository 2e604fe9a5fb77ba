"""A per-frame application rule: apply a roadblock's prompts only where the frame looks like its challenging scene.

At deployment a vehicle has no labels, so the rule reads only the frame's own
inputs through the frozen planner (and, for the ``stage1`` feature, the
roadblock's P_A), and its parameters are stored with the prompt pair. It is a
logistic regression on standardised features, fitted on the roadblock's
training frames with an L2 penalty; a frame is accepted when p(challenging) > the gate's threshold (0.5 unless
the settings ask for a stricter rule, which gives fewer normal frames the prompts at the cost of some hard ones).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from clap.train.stages import frame_feature


@dataclass(frozen=True)
class Gate:
    feature: str  # "visual", "stage1_suffix" or "stage1_prompt_rows" (h(P_A) as stage 1 reads it)
    weight: torch.Tensor  # (d,)
    bias: torch.Tensor  # ()
    mean: torch.Tensor  # (d,)
    std: torch.Tensor  # (d,)
    layer: int = 0
    prompt: torch.Tensor | None = None  # the P_A a stage-1 feature is read with (1, m, d)
    n_reserved: int = 0  # rows of P_B reserved (left out, positions kept) behind P_A when reading
    threshold: float = 0.5  # accept a frame when p(challenging) exceeds it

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
    def features(self, model, emb, cache=None) -> torch.Tensor:
        """(B, d) the gate's input for frames embedded as ``emb``: only the frame's inputs and the stored P_A."""
        return frame_feature(model, emb, cache, self.feature, self.layer, self.prompt, self.n_reserved)


def fit_gate(features: torch.Tensor, challenging: torch.Tensor, feature: str, l2: float = 1e-2,
             steps: int = 200, layer: int = 0, prompt: torch.Tensor | None = None, n_reserved: int = 0,
             threshold: float = 0.5) -> Gate:
    """Class-balanced logistic regression by L-BFGS (small: d weights, a few hundred frames)."""
    x = features.detach().float()
    y = challenging.float()
    if y.min() == y.max():
        raise ValueError("a gate needs both challenging and normal training frames")
    mean, std = x.mean(dim=0), x.std(dim=0).clamp_min(1e-6)
    z = (x - mean) / std
    # balanced: each class weighs half, so a roadblock that is mostly challenging does not learn "always on"
    w_pos, w_neg = 0.5 / y.mean(), 0.5 / (1 - y.mean())
    sample_w = torch.where(y > 0, w_pos, w_neg)
    weight = torch.zeros(z.shape[1], requires_grad=True)
    bias = torch.zeros((), requires_grad=True)
    opt = torch.optim.LBFGS([weight, bias], lr=1.0, max_iter=steps, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = (F.binary_cross_entropy_with_logits(z @ weight + bias, y, reduction="none") * sample_w).mean()
        loss = loss + l2 * weight.square().sum()
        loss.backward()
        return loss

    opt.step(closure)
    return Gate(feature, weight.detach(), bias.detach(), mean, std, layer, prompt, n_reserved, threshold)
