"""Trajectories of the frozen backbone with a method's prompts or notice applied, on labelled frames."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from clap.metrics import ade, fde
from clap.planner.backbone import Backbone
from clap.planner.data import PlannerData
from clap.prompting.prompt_set import PromptSet


@dataclass(frozen=True)
class Predictions:
    trajectory: np.ndarray  # (N, 8, 3)
    readout: np.ndarray  # (N, d) at the prompt layer
    ade: np.ndarray  # (N,)
    fde: np.ndarray  # (N,)
    applied: np.ndarray | None = None  # (N,) bool: frames the gate gave the prompts (None: no gate)


def _chunks(data: PlannerData, batch_size: int, by_roadblock: bool) -> list[np.ndarray]:
    """Frame indices in batches; with ``by_roadblock``, no batch mixes roadblocks (a notice is one roadblock's
    text, and a backbone that reads it as tokens needs the same tokens in every row of a batch)."""
    if not by_roadblock:
        return [np.arange(s, min(s + batch_size, len(data))) for s in range(0, len(data), batch_size)]
    out = []
    for rb in dict.fromkeys(data.roadblock_ids):
        idx = np.array([i for i, r in enumerate(data.roadblock_ids) if r == rb])
        out += [idx[s:s + batch_size] for s in range(0, len(idx), batch_size)]
    return out


@torch.no_grad()
def predict_frames(model: Backbone, data: PlannerData, pset: PromptSet | None, layer: int,
                   notice: dict[str, list[str]] | None = None, batch_size: int = 256) -> Predictions:
    """Every frame with ``pset``'s prompts spliced in (None: none), or with its roadblock's notice words."""
    order, trajs, reads, applied = [], [], [], []
    if pset is not None:  # a file loads on the CPU; the backbone's rows may be elsewhere
        pset = pset.to(next(model.parameters()).device)
    for idx in _chunks(data, batch_size, notice is not None):
        words = None if notice is None else [notice.get(data.roadblock_ids[i], []) for i in idx]
        batch = model.inputs(data, idx, words)
        prompts = list(pset.prompts) if pset is not None else []
        emb = model.embed(batch)
        # the visual rows never depend on the prompts: one prefix pass serves the prompted forward, the gate's
        # view and the frozen forward alike (equal to full forwards, tests/planner/test_prefix_cache.py); an adapter
        # changes them, so its prefix is its own
        adapted = {} if pset is None or pset.adapter is None else {"adapter": pset.adapter}
        gated = pset is not None and pset.gate is not None
        # the gate reads, and the frames it rejects keep, the frozen planner's own prefix
        frozen_cache = model.cache_prefix(emb) if gated or not adapted else None
        cache = model.cache_prefix(emb, **adapted) if adapted else frozen_cache
        if pset is not None and pset.mixture is not None:  # the last prompt, conditioned on each frame
            prompts[-1] = pset.mixture.prompt_rows(prompts[-1], pset.mixture.features(model, emb, cache))
        out = model.run(emb, prompts, layer=layer, cache=cache, **adapted)
        traj = out.trajectory
        if gated:  # frames the rule rejects keep the frozen output
            accept = pset.gate.accept(pset.gate.features(model, emb, frozen_cache))
            if not accept.all():
                traj = torch.where(accept[:, None, None], traj,
                                   model.run(emb, [], layer=layer, cache=frozen_cache).trajectory)
            applied.append(accept.cpu().numpy())
        order.append(idx)
        trajs.append(traj.float().cpu().numpy())
        reads.append(out.readout.float().cpu().numpy())
    back = np.argsort(np.concatenate(order), kind="stable")  # chunks by roadblock: back to the frames' order
    traj = np.concatenate(trajs).astype(np.float64)[back]
    gt = data.future.numpy()
    return Predictions(traj, np.concatenate(reads)[back], ade(traj, gt), fde(traj, gt),
                       np.concatenate(applied)[back] if applied else None)
