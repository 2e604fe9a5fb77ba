"""The last block a forward runs computes only the rows read from it, and that changes no bit of any output or
gradient: prompt training, evaluation and pretraining give exactly what the full forward gives."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from clap.planner import reference
from clap.planner.reference import PlannerConfig, ReferencePlanner
from tests.fakes.planners import fake_data

CFG = PlannerConfig()  # the shipped shapes: the trimming follows the attention kernel's blocks of query rows
B = 8  # the shipped methods' batch size


def _planner(trainable: bool = False) -> ReferencePlanner:
    torch.manual_seed(3)
    m = ReferencePlanner(CFG)
    for p in m.parameters():
        if p.dim() > 1:
            torch.nn.init.normal_(p, std=0.05)
        p.requires_grad_(trainable)
    return m.eval()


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


def test_pretraining_weight_gradients_are_bitwise_the_full_ones(monkeypatch):
    """Pretraining trains every weight through the same forward (filler rows in the prompt slot): the weights'
    gradients sum over rows, so they too must not see the trimming."""
    model = _planner(trainable=True)
    batch = fake_data(32, cfg=CFG).batch(np.arange(32))

    def grads():
        model.zero_grad(set_to_none=True)
        out = model(batch, [model.filler_rows(CFG.max_filler, 32, torch.Generator().manual_seed(1))])
        out.trajectory.square().sum().backward()
        return [p.grad.clone() for p in model.parameters()]

    trimmed = grads()
    _untrimmed(monkeypatch)
    for a, b in zip(trimmed, grads()):
        assert torch.equal(a, b)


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
