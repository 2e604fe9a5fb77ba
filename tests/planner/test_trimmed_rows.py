"""The last block a forward runs computes only the rows read from it, and that changes no bit of any output or
gradient: prompt training, evaluation and pretraining give exactly what the full forward gives."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from clap.planner import reference
from clap.planner.reference import PlannerConfig, ReferencePlanner
from tests.fakes.planners import fake_data, random_planner

CFG = PlannerConfig()  # the shipped shapes: the trimming follows the attention kernel's blocks of query rows
B = 8  # the shipped methods' batch size


def _planner(trainable: bool = False) -> ReferencePlanner:
    return random_planner(3, frozen=not trainable, cfg=CFG)


def _untrimmed(monkeypatch) -> None:
    monkeypatch.setattr(reference, "_trim_start", lambda first_needed, rows: 0)


def _outputs_and_grads(model, emb, prompts, **kwargs):
    for p in [*prompts, *model.parameters()]:
        p.grad = None
    out = model.run(emb, prompts, **kwargs)
    loss = out.readout.square().sum()
    if out.trajectory is not None:
        loss = loss + out.trajectory.square().sum()
    if out.prompt_readout is not None:
        loss = loss + out.prompt_readout.square().sum()
    loss.backward()
    tensors = [out.readout, out.visual, out.trajectory, out.prompt_readout]
    grads = [p.grad for p in prompts] + [p.grad for p in model.parameters() if p.requires_grad]
    return [t.detach().clone() if t is not None else None for t in tensors + grads]


def _rows(n: int) -> torch.nn.Parameter:
    return torch.nn.Parameter(torch.randn(1, n, CFG.d_model) * 0.1)


# (prompt rows, run's keywords, use the prefix cache): stage 1's readout of P_A with P_B's slot left out, stage 2
# with P_A and P_B trained as one prompt, a frozen P_A before P_B, the uncached path (the prefix's rows in the
# sequence too), the first prompt's own readout, a masked prompt, and a sequence too long to trim (192 rows or more)
CASES = {
    "stage1": ((50, 50), dict(layer=0, dropped_prompts=(1,), readout_only=True), True),
    "stage2": ((100,), dict(layer=0), True),
    "p_a_then_p_b": ((50, 50), dict(layer=0), True),
    "uncached": ((50, 50), dict(layer=0), False),
    "prompt_readout": ((50, 50), dict(layer=0, readout_only=True, prompt_readout=True), True),
    "masked": ((50, 50), dict(layer=1, masked_prompts=(0,)), True),
    "long": ((120, 60), dict(layer=0), False),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_trimmed_forward_and_gradients_are_bitwise_the_full_ones(case, monkeypatch):
    sizes, kwargs, use_cache = CASES[case]
    model = _planner()
    emb = model.embed(fake_data(B, cfg=CFG).batch(np.arange(B)))
    cache = model.cache_prefix(emb) if use_cache else None
    torch.manual_seed(0)
    prompts = [_rows(n) for n in sizes]
    if case == "stage1":
        prompts[1] = torch.zeros(1, 50, CFG.d_model)  # the reserved slot is not trained
    trainable = [p for p in prompts if p.requires_grad]
    trimmed = _outputs_and_grads(model, emb, prompts, cache=cache, **kwargs)[:4 + len(trainable)]
    _untrimmed(monkeypatch)
    full = _outputs_and_grads(model, emb, prompts, cache=cache, **kwargs)[:4 + len(trainable)]
    for a, b in zip(trimmed, full):
        assert (a is None) == (b is None)
        if a is not None:
            assert torch.equal(a, b)


def _last_block_rows(model) -> list[int]:
    rows = []
    model.blocks[-1].register_forward_hook(lambda mod, args, out: rows.append(out[0].shape[1]))
    return rows


def test_a_planner_whose_weights_train_is_not_trimmed_and_without_gradients_it_is(monkeypatch):
    """A weight's gradient sums over every row of the batch, and trimmed rows regroup that sum (a low-rank
    adapter's gradients moved in the last digits): where weights train, every row is computed. The same planner
    without gradients is trimmed, with bitwise the same trajectories. (Pretraining's own forward reads the visual
    rows at the last block, so it computes every row anyway.)"""
    model = _planner(trainable=True)
    rows = _last_block_rows(model)
    emb = model.embed(fake_data(32, cfg=CFG).batch(np.arange(32)))
    filler = [model.filler_rows(CFG.max_filler, 32, torch.Generator().manual_seed(1)).detach()]
    t = emb.prefix.shape[1] + CFG.max_filler + emb.suffix.shape[1]  # 89 rows, the queries from row 81
    model.run(emb, filler, layer=0).trajectory.square().sum().backward()
    assert rows == [t]
    with torch.no_grad():
        trimmed = model.run(emb, filler, layer=0).trajectory
        _untrimmed(monkeypatch)
        full = model.run(emb, filler, layer=0).trajectory
    assert rows == [t, t - 64, t] and torch.equal(trimmed, full)


def test_the_last_block_computes_fewer_rows_than_it_reads():
    model = _planner()
    emb = model.embed(fake_data(B, cfg=CFG).batch(np.arange(B)))
    cache = model.cache_prefix(emb)
    rows = []
    hooks = [block.register_forward_hook(lambda mod, args, out: rows.append((args[0].shape[1], out[0].shape[1])))
             for block in model.blocks]
    model.run(emb, [_rows(100)], layer=0, cache=cache)
    for h in hooks:
        h.remove()
    t = 100 + emb.suffix.shape[1]  # 116 rows after the cached prefix
    assert rows[:2] == [(t, t), (t, t)]
    assert rows[2] == (t, t - 96)  # the queries' 8 rows, rounded down to a 32-row block: 96 rows never computed


def test_a_low_rank_adapter_is_not_trimmed():
    """An adapter trains updates of every block's projections: their gradients sum over rows, so even its uncached
    forward (73 rows, which a frozen planner computes from row 64) runs every row."""
    from clap.prompting.adapter import LowRankAdapter

    model = _planner()
    rows = _last_block_rows(model)
    emb = model.embed(fake_data(B, cfg=CFG).batch(np.arange(B)))
    d, rank = CFG.d_model, 4
    g = torch.Generator().manual_seed(2)
    pairs = [tuple(torch.nn.Parameter(torch.randn(*shape, generator=g) * 0.05)
                   for shape in ((rank, d), (rank, d), (3 * d, rank), (d, rank))) for _ in range(CFG.n_layers)]
    adapter = LowRankAdapter(tuple(p[:2] for p in pairs), tuple(p[2:] for p in pairs))
    model.run(emb, [], layer=0, adapter=adapter).trajectory.sum().backward()
    model.run(emb, [], layer=0)
    t = emb.prefix.shape[1] + emb.suffix.shape[1]
    assert rows == [t, t - 64]
