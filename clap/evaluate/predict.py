"""Trajectories of the frozen planner with a method's prompts or notice applied, on labelled frames."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from clap.metrics import ade, fde
from clap.planner.data import PlannerData
from clap.planner.reference import ReferencePlanner
from clap.train.methods import PromptPair


@dataclass(frozen=True)
class Predictions:
    trajectory: np.ndarray  # (N, 8, 3)
    readout: np.ndarray  # (N, d) at the prompt layer
    ade: np.ndarray  # (N,)
    fde: np.ndarray  # (N,)
    applied: np.ndarray | None = None  # (N,) bool: frames the gate gave the prompts (None: no gate)


@torch.no_grad()
def predict_frames(model: ReferencePlanner, data: PlannerData, pair: PromptPair | None, layer: int,
                   notice: dict[str, list[str]] | None = None, batch_size: int = 256) -> Predictions:
    """Every frame with ``pair``'s prompts spliced in (None: none), or with its roadblock's notice words."""
    trajs, reads, applied = [], [], []
    hint_rows = {}
    if notice is not None:  # one hint row per roadblock, as the backbone tokenises its words
        hint_rows = {rb: model.notice(data.batch([0]), notice.get(rb, []))["hints"][0]
                     for rb in set(data.roadblock_ids)}
    for start in range(0, len(data), batch_size):
        idx = np.arange(start, min(start + batch_size, len(data)))
        batch = data.batch(idx)
        if notice is not None:
            batch = {**batch, "hints": torch.stack([hint_rows[data.roadblock_ids[i]] for i in idx])}
        prompts = list(pair.prompts) if pair is not None else []
        emb = model.embed(batch)
        # the visual rows never depend on the prompts: one prefix pass serves the prompted forward, the gate's
        # view and the frozen forward alike (equal to full forwards, tests/test_prefix_cache.py)
        cache = model.cache_prefix(emb)
        if pair is not None and pair.mixture is not None:  # the last prompt, conditioned on each frame
            prompts[-1] = pair.mixture.prompt_rows(prompts[-1], pair.mixture.features(model, emb, cache))
        out = model.run(emb, prompts, layer=layer, cache=cache)
        traj = out.trajectory
        if pair is not None and pair.gate is not None:  # frames the rule rejects keep the frozen output
            accept = pair.gate.accept(pair.gate.features(model, emb, cache))
            if not accept.all():
                traj = torch.where(accept[:, None, None], traj, model.run(emb, [], layer=layer, cache=cache).trajectory)
            applied.append(accept.numpy())
        trajs.append(traj.numpy())
        reads.append(out.readout.numpy())
    traj = np.concatenate(trajs).astype(np.float64)
    gt = data.future.numpy()
    return Predictions(traj, np.concatenate(reads), ade(traj, gt), fde(traj, gt),
                       np.concatenate(applied) if applied else None)
