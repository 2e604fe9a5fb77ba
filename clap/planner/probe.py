"""A linear probe: multinomial logistic regression on frozen features, fit with L-BFGS."""

from __future__ import annotations

import numpy as np
import torch


def fit_probe(x: np.ndarray, labels: list[str], l2: float = 1e-3, steps: int = 200) -> tuple:
    """Fit on standardised features; returns a probe for ``probe_predict``."""
    classes = sorted(set(labels))
    y = torch.tensor([classes.index(lab) for lab in labels])
    xt = torch.as_tensor(x, dtype=torch.float64)
    mean, std = xt.mean(0), xt.std(0) + 1e-6
    xs = (xt - mean) / std
    w = torch.zeros(xs.shape[1], len(classes), dtype=torch.float64, requires_grad=True)
    b = torch.zeros(len(classes), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=steps, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(xs @ w + b, y) + l2 * (w * w).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return classes, mean, std, w.detach(), b.detach()


def probe_predict(probe: tuple, x: np.ndarray) -> list[str]:
    classes, mean, std, w, b = probe
    xs = (torch.as_tensor(x, dtype=torch.float64) - mean) / std
    return [classes[i] for i in (xs @ w + b).argmax(1).tolist()]
