"""Route cutting: traversals within a run, balanced pieces of at most 14 frames."""

import numpy as np
import pytest

from clap.navsim.routes import RouteSpan, balanced_pieces, route_spans


@pytest.mark.parametrize(
    "length, pieces",
    [(1, [1]), (14, [14]), (15, [8, 7]), (28, [14, 14]), (29, [10, 10, 9]), (30, [10, 10, 10]), (0, [])],
)
def test_balanced_pieces(length, pieces):
    assert balanced_pieces(length, 14) == pieces
    assert sum(pieces) == length


def test_traversals_split_at_roadblock_changes_and_gaps_and_skip_unassigned_frames():
    runs = np.array([0] * 10 + [1] * 6)
    rbs = ["A"] * 4 + [None] * 2 + ["B"] * 4 + ["B"] * 3 + ["A"] * 3
    spans = route_spans(runs, rbs, max_frames=14)
    assert spans == [RouteSpan("A", 0, 4), RouteSpan("B", 6, 10), RouteSpan("B", 10, 13), RouteSpan("A", 13, 16)]


def test_long_traversal_is_cut_into_balanced_pieces():
    spans = route_spans(np.zeros(30, int), ["A"] * 30, max_frames=14)
    assert [(s.start, s.stop) for s in spans] == [(0, 10), (10, 20), (20, 30)]


def test_returning_to_a_roadblock_is_a_new_traversal():
    spans = route_spans(np.zeros(6, int), ["A", "A", "B", "B", "A", "A"], max_frames=14)
    assert [(s.roadblock_id, s.start, s.stop) for s in spans] == [("A", 0, 2), ("B", 2, 4), ("A", 4, 6)]


def test_invalid_spans_and_sizes_are_refused():
    with pytest.raises(ValueError):
        RouteSpan("A", 3, 3)
    with pytest.raises(ValueError):
        route_spans(np.zeros(2, int), ["A", "A"], max_frames=0)
