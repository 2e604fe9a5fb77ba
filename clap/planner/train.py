"""Pretraining and fine-tuning of the reference planner (every weight trained).

Pretraining puts a random-length run of filler rows (embedded random "text"
tokens, zero rows included) into the prompt slot of every batch, so rows
inserted there later are in distribution; and it attaches the roadblock's
scene word (a map annotation) as a hint token to a share of frames, so an
explicit notice means something to the planner. No row is trained to help a
scenario.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from clap.planner.data import SCENE_WORDS, PlannerData
from clap.planner.reference import ReferencePlanner
from clap.progress import progress


@dataclass(frozen=True, slots=True)
class TrainSettings:
    epochs: int = 14
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.01
    hint_rate: float = 0.3  # share of frames that carry their roadblock's scene word
    filler: bool = True  # random-length filler rows in the prompt slot
    heading_weight: float = 0.5
    seed: int = 0


def trajectory_loss(pred: torch.Tensor, gt: torch.Tensor, heading_weight: float = 0.5) -> torch.Tensor:
    """Mean waypoint (x, y) distance (ADE) plus a weighted mean absolute heading error."""
    ade = torch.linalg.norm(pred[..., :2] - gt[..., :2], dim=-1).mean()
    return ade + heading_weight * (pred[..., 2] - gt[..., 2]).abs().mean()


def _hints(data: PlannerData, idx: np.ndarray, words: dict[str, str], rate: float, gen: torch.Generator) -> torch.Tensor:
    hints = torch.zeros(len(idx), 2, dtype=torch.long)
    attach = torch.rand(len(idx), generator=gen) < rate
    for j, i in enumerate(idx.tolist()):
        word = words.get(data.roadblock_ids[i] or "", None)
        if attach[j] and word is not None:
            hints[j, 0] = SCENE_WORDS.index(word)
    return hints


def train(model: ReferencePlanner, data: PlannerData, settings: TrainSettings, words: dict[str, str] | None = None,
          description: str = "pretrain", show_progress: bool | None = None) -> list[float]:
    """Train every weight of ``model`` on ``data``; returns the mean loss of each epoch."""
    torch.manual_seed(settings.seed)
    gen = torch.Generator().manual_seed(settings.seed)
    rng = np.random.default_rng(settings.seed)
    opt = torch.optim.AdamW(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    steps_per_epoch = max(1, -(-len(data) // settings.batch_size))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=settings.lr, total_steps=settings.epochs * steps_per_epoch,
                                                pct_start=0.15)
    words = words or {}
    model.train()
    losses = []
    with progress(description, settings.epochs * steps_per_epoch, show_progress) as advance:
        for _ in range(settings.epochs):
            order = rng.permutation(len(data))
            total = 0.0
            for k in range(steps_per_epoch):
                idx = order[k * settings.batch_size:(k + 1) * settings.batch_size]
                batch = data.batch(idx, _hints(data, idx, words, settings.hint_rate, gen))
                prompts = None
                if settings.filler:
                    n = int(torch.randint(0, model.cfg.max_filler + 1, (1,), generator=gen))
                    prompts = [model.filler_rows(n, len(idx), gen)] if n else None
                out = model(batch, prompts=prompts)
                loss = trajectory_loss(out.trajectory, data.future[idx], settings.heading_weight)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
                opt.step()
                sched.step()
                total += loss.item() * len(idx)
                advance()
            losses.append(total / len(data))
    model.eval()
    return losses
