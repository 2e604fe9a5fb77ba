"""Fitting a roadblock's per-frame gate (clap/prompting/gate.py) on its training frames."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from clap.prompting.gate import Gate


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
    weight = torch.zeros(z.shape[1], requires_grad=True, device=z.device)
    bias = torch.zeros((), requires_grad=True, device=z.device)
    opt = torch.optim.LBFGS([weight, bias], lr=1.0, max_iter=steps, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = (F.binary_cross_entropy_with_logits(z @ weight + bias, y, reduction="none") * sample_w).mean()
        loss = loss + l2 * weight.square().sum()
        loss.backward()
        return loss

    opt.step(closure)
    return Gate(feature, weight.detach(), bias.detach(), mean, std, layer, prompt, n_reserved, threshold)
