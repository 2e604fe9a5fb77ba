"""SupCon against a hand computation on a small case."""

import math

import pytest
import torch

from clap.train.supcon import supcon_loss


def _by_hand(z, challenging, labels, tau, lam):
    """The formula written out with loops over normalised vectors."""
    n = len(z)
    z = [[v / math.hypot(*row) for v in row] for row in z]
    dot = lambda a, b: sum(x * y for x, y in zip(a, b))  # noqa: E731
    terms = []
    for i in range(n):
        if not challenging[i]:
            continue
        weights = {p: (1.0 if labels[p] == labels[i] else lam) for p in range(n) if p != i and challenging[p]}
        if sum(weights.values()) == 0:
            continue
        denom = sum(math.exp(dot(z[i], z[k]) / tau) for k in range(n) if k != i)
        s = sum(w * math.log(math.exp(dot(z[i], z[p]) / tau) / denom) for p, w in weights.items())
        terms.append(-s / sum(weights.values()))
    return sum(terms) / len(terms)


CASE = dict(
    z=[[1.0, 0.0], [0.8, 0.6], [0.0, 1.0], [-1.0, 0.2], [0.6, -0.8]],
    challenging=[True, True, False, True, False],
    labels=[0, 0, 1, 1, 2],
)


@pytest.mark.parametrize("tau, lam", [(1.0, 0.0), (0.1, 0.0), (0.5, 0.3)])
def test_matches_the_hand_computation(tau, lam):
    got = supcon_loss(torch.tensor(CASE["z"]) * 3.0, torch.tensor(CASE["challenging"]), torch.tensor(CASE["labels"]),
                      tau=tau, lam=lam)
    assert got.item() == pytest.approx(_by_hand(CASE["z"], CASE["challenging"], CASE["labels"], tau, lam), rel=1e-5)


def test_a_two_frame_case_in_closed_form():
    # anchors 0 and 1 are each other's only positive; frame 2 is normal. tau = 1:
    # z0.z1 = 0.8, z0.z2 = 0 -> loss_0 = -log(e^0.8 / (e^0.8 + e^0)); z1.z2 = 0.6 -> loss_1 = -log(e^0.8 / (e^0.8 + e^0.6))
    z = torch.tensor([[1.0, 0.0], [0.8, 0.6], [0.0, 1.0]])
    got = supcon_loss(z, torch.tensor([True, True, False]), torch.tensor([0, 0, 1]), tau=1.0)
    l0 = -math.log(math.exp(0.8) / (math.exp(0.8) + 1.0))
    l1 = -math.log(math.exp(0.8) / (math.exp(0.8) + math.exp(0.6)))
    assert got.item() == pytest.approx((l0 + l1) / 2, rel=1e-6)


def test_anchors_without_positives_are_excluded_and_large_logits_are_stable():
    z = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    # frame 0's label is unique and lam = 0: it has no positive; only frames 1 and 2 are anchors
    only = supcon_loss(z, torch.tensor([True, True, True]), torch.tensor([5, 1, 1]), tau=1.0)
    by_hand = _by_hand(z.tolist(), [True, True, True], [5, 1, 1], 1.0, 0.0)
    assert only.item() == pytest.approx(by_hand, rel=1e-6)
    tiny_tau = supcon_loss(z, torch.tensor([True, True, True]), torch.tensor([5, 1, 1]), tau=1e-3)
    assert torch.isfinite(tiny_tau)


def test_no_positive_pair_gives_zero_with_a_graph():
    h = torch.randn(4, 3, requires_grad=True)
    loss = supcon_loss(h, torch.tensor([True, False, False, False]), torch.tensor([0, 0, 0, 0]))
    assert loss.item() == 0.0
    loss.backward()
    assert h.grad is not None


def test_gradient_pulls_positives_together():
    h = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]], requires_grad=True)
    supcon_loss(h, torch.tensor([True, True, False]), torch.tensor([0, 0, 1]), tau=0.5).backward()
    # descending the gradient moves anchor 0 towards its positive (frame 1, along +y)
    assert -h.grad[0, 1] > 0
