"""Supervised contrastive loss with challenging anchors (Khosla et al. 2020, as CLAP's stage 1 uses it).

    L = -1/|A| sum_{i in A} 1/sum_p w_ip  sum_{p in P(i)} w_ip log( exp(z_i.z_p / tau) / sum_{k != i} exp(z_i.z_k / tau) )

Anchors are challenging frames; P(i) are the other challenging frames, weighted
w_ip = 1 when i and p share a fine-grained label and ``lam`` otherwise; the
denominator runs over every other frame, challenging and normal. Anchors whose
weights sum to zero have no positive and are left out of the mean. Logits are
shifted by their row maximum before exponentiating (the loss is unchanged).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def supcon_loss(h: torch.Tensor, challenging: torch.Tensor, labels: torch.Tensor, tau: float = 0.1,
                lam: float = 0.0, normalise: bool = True) -> torch.Tensor:
    """h: (N, d) readouts; challenging: (N,) bool; labels: (N,) integer fine-label codes."""
    if h.shape[0] != challenging.shape[0] or h.shape[0] != labels.shape[0]:
        raise ValueError("h, challenging and labels must have the same length")
    z = F.normalize(h.float(), dim=1) if normalise else h.float()
    n = z.shape[0]
    eye = torch.eye(n, dtype=torch.bool, device=z.device)
    logits = (z @ z.T) / tau
    logits = logits.masked_fill(eye, float("-inf"))
    logits = logits - logits.max(dim=1, keepdim=True).values.detach()
    log_prob = logits - torch.logsumexp(logits, dim=1, keepdim=True)
    same = labels[:, None] == labels[None, :]
    pair = challenging[:, None] & challenging[None, :] & ~eye
    w = torch.where(same, torch.ones((), device=z.device), torch.full((), float(lam), device=z.device)) * pair
    w_sum = w.sum(dim=1)
    anchors = challenging & (w_sum > 0)
    if not anchors.any():
        return (z * 0).sum()  # no positive pair: a zero that keeps the graph
    per_anchor = -(w * log_prob.masked_fill(eye, 0.0)).sum(dim=1) / w_sum.clamp_min(1e-12)
    return per_anchor[anchors].mean()
