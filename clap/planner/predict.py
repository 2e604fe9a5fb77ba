"""Batched inference of any frozen backbone on a split's frames."""

from __future__ import annotations

import numpy as np
import torch

from clap.planner.backbone import Backbone
from clap.planner.data import PlannerData


@torch.no_grad()
def predict(model: Backbone, data: PlannerData, batch_size: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Trajectories (N, 8, 3) and pooled visual rows at the last layer (N, d), with no prompt."""
    model.eval()
    trajs, feats = [], []
    for start in range(0, len(data), batch_size):
        idx = np.arange(start, min(len(data), start + batch_size))
        out = model.run(model.embed(model.inputs(data, idx)))
        trajs.append(out.trajectory.float().cpu().numpy())
        feats.append(out.visual.float().cpu().numpy())
    return np.concatenate(trajs), np.concatenate(feats)
