"""CLAP's two stages for one roadblock, on a frozen backbone with a prefix cache.

Readout (docs/method.md): h = mean over the suffix rows (every row after P_B)
of the output of block ``settings.layer``. "h(P_A) without P_B" is the forward
with P_B left out and every position id kept, which equals masking P_B's
columns (tests/test_planner.py); P_A is frozen in stage 2, so h(P_A) is computed
once before it. The frames' visual rows never depend on the prompts, so their
keys and values are cached once per roadblock and reused by every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from clap.planner.backbone import Embedded
from clap.planner.reference import PrefixCache, ReferencePlanner
from clap.train.settings import ClapSettings
from clap.train.supcon import supcon_loss


@dataclass(frozen=True)
class RoadblockInputs:
    """One roadblock's training frames, embedded and cached once."""

    emb: Embedded
    cache: PrefixCache
    future: torch.Tensor  # (N, 8, 3)
    challenging: torch.Tensor  # (N,) bool
    labels: torch.Tensor  # (N,) fine-label codes

    def __len__(self) -> int:
        return self.future.shape[0]

    def take(self, idx: torch.Tensor) -> tuple[Embedded, PrefixCache]:
        e = self.emb
        return Embedded(e.prefix[idx], e.suffix[idx], e.n_queries, e.base[idx]), self.cache.select(idx)


@torch.no_grad()
def prepare(model: ReferencePlanner, batch: dict[str, torch.Tensor], future: torch.Tensor, challenging: torch.Tensor,
            labels: torch.Tensor) -> RoadblockInputs:
    emb = model.embed(batch)
    return RoadblockInputs(emb, model.cache_prefix(emb), future, challenging.bool(), labels.long())


def init_prompt(rows: int, model: ReferencePlanner, inputs: RoadblockInputs, settings: ClapSettings,
                gen: torch.Generator) -> torch.nn.Parameter:
    x = torch.randn(1, rows, model.d_model, generator=gen)
    if settings.init == "token_norm":  # rows as long as the planner's own input rows
        x = x / x.norm(dim=-1, keepdim=True) * inputs.emb.suffix.norm(dim=-1).mean()
    return torch.nn.Parameter(x * settings.init_scale)


def _batches(n: int, size: int, gen: torch.Generator):
    order = torch.randperm(n, generator=gen)
    for start in range(0, n, size):
        yield order[start:start + size]


def _readout(model, inputs, idx, prompts, settings, dropped=()):
    emb, cache = inputs.take(idx)
    return model.run(emb, prompts, layer=settings.layer, dropped_prompts=dropped, cache=cache)


def stage1(model: ReferencePlanner, inputs: RoadblockInputs, settings: ClapSettings,
           gen: torch.Generator) -> tuple[torch.Tensor, list[float]]:
    """Train P_A with SupCon on h(P_A) (P_B's rows reserved but left out)."""
    p_a = init_prompt(settings.m, model, inputs, settings, gen)
    slot_b = torch.zeros(1, settings.n, model.d_model)
    opt = torch.optim.Adam([p_a], lr=settings.lr)
    losses = []
    for _ in range(settings.stage1_epochs):
        total, count = 0.0, 0
        for idx in _batches(len(inputs), settings.batch_size, gen):
            h = _readout(model, inputs, idx, [p_a, slot_b], settings, dropped=(1,)).readout
            loss = supcon_loss(h, inputs.challenging[idx], inputs.labels[idx], settings.tau, settings.supcon_lambda)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total, count = total + loss.item() * len(idx), count + len(idx)
        losses.append(total / count)
    return p_a.detach(), losses


@torch.no_grad()
def readout_without_b(model: ReferencePlanner, inputs: RoadblockInputs, p_a: torch.Tensor | None,
                      settings: ClapSettings) -> torch.Tensor:
    """(N, d) h(P_A) with P_B left out (positions kept); with no P_A, the frozen readout."""
    idx = torch.arange(len(inputs))
    if p_a is None:  # the frozen planner exactly as evaluated: no prompt rows at all
        return _readout(model, inputs, idx, [], settings).readout
    return _readout(model, inputs, idx, [p_a, torch.zeros(1, settings.n, model.d_model)], settings,
                    dropped=(1,)).readout


def directions(h: torch.Tensor, challenging: torch.Tensor, k: int) -> torch.Tensor:
    """(k, d) top-k right singular vectors of the challenging residuals against the normal mean, signs fixed
    so that the challenging residuals project positively on each (SVD signs are arbitrary)."""
    if challenging.all() or not challenging.any():
        raise ValueError("directions need both challenging and normal frames")
    residual = h[challenging] - h[~challenging].mean(dim=0)
    _, _, vh = torch.linalg.svd(residual, full_matrices=False)
    d = vh[:k].clone()
    sign = torch.sign((residual @ d.T).mean(dim=0))
    sign[sign == 0] = 1.0
    return d * sign[:, None]


def random_directions(k: int, dim: int, gen: torch.Generator) -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.randn(dim, k, generator=gen))
    return q.T.contiguous()


def _ade(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    return torch.linalg.norm(pred[..., :2] - gt[..., :2], dim=-1).mean(dim=-1)


@dataclass(frozen=True)
class Stage2Losses:
    total: list[float]
    plan: list[float]
    direction: list[float]
    reg: list[float]


def stage2(model: ReferencePlanner, inputs: RoadblockInputs, p_a: torch.Tensor | None, d_star: torch.Tensor | None,
           settings: ClapSettings, gen: torch.Generator, lambda_dir: float, lambda_reg: float,
           rows: int | None = None) -> tuple[torch.Tensor, Stage2Losses]:
    """Train P_B (P_A frozen) on L_plan + lambda_dir L_dir + lambda_reg L_reg.

    With ``p_a=None`` the trained prompt stands alone in the slot (the soft-prompt
    baseline, ``rows`` rows); the regulariser then compares against the frozen planner.
    """
    p_b = init_prompt(rows or settings.n, model, inputs, settings, gen)
    h_ref = readout_without_b(model, inputs, p_a, settings)
    frozen_traj = None
    if settings.extra_loss == "normal_consistency":
        with torch.no_grad():
            frozen_traj = _readout(model, inputs, torch.arange(len(inputs)), [], settings).trajectory
    opt = torch.optim.Adam([p_b], lr=settings.lr)
    log = Stage2Losses([], [], [], [])
    for _ in range(settings.stage2_epochs):
        sums = [0.0, 0.0, 0.0, 0.0]
        count = 0
        for idx in _batches(len(inputs), settings.batch_size, gen):
            prompts = [p_b] if p_a is None else [p_a, p_b]
            out = _readout(model, inputs, idx, prompts, settings)
            ch = inputs.challenging[idx]
            ade = _ade(out.trajectory, inputs.future[idx])
            l_plan = ade[ch].mean() if ch.any() else ade.sum() * 0
            h, h0 = out.readout, h_ref[idx]
            if settings.normalise_h:
                h, h0 = F.normalize(h, dim=-1), F.normalize(h0, dim=-1)
            dh = h - h0
            l_dir = -(dh[ch] @ d_star.T).sum(dim=1).mean() if (d_star is not None and ch.any()) else dh.sum() * 0
            l_reg = dh[~ch].square().sum(dim=1).mean() if (~ch).any() else dh.sum() * 0
            loss = l_plan + lambda_dir * l_dir + lambda_reg * l_reg
            if frozen_traj is not None and (~ch).any():
                loss = loss + settings.extra_weight * _ade(out.trajectory[~ch], frozen_traj[idx][~ch]).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            for j, v in enumerate((loss, l_plan, l_dir, l_reg)):
                sums[j] += v.item() * len(idx)
            count += len(idx)
        for lst, v in zip((log.total, log.plan, log.direction, log.reg), sums):
            lst.append(v / count)
    return p_b.detach(), log
