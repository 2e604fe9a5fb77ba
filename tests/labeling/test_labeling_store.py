"""The labeling tables: what a commit appends, what counts as a route's state, and that a retried commit does not
count anything twice."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from clap.catalog import Catalog
from clap.labeling.base import LabelOutcome
from clap.labeling.cost import Usage
from clap.labeling.routes import RouteFrame, RouteInput
from clap.labeling.segments import Segment
from clap.labeling.store import commit_outcomes, current_requests, current_segments, request_history
from clap.navsim.map_context import MapContext


def _route(tmp_path, name: str, n: int = 6) -> RouteInput:
    image = tmp_path / "f.jpg"
    cv2.imwrite(str(image), np.zeros((9, 16, 3), np.uint8))
    frames = tuple(RouteFrame(f"{name}{i}", 0.5 * i, 10.0, 0.0, 0.0, 5.0 * i, 0.0, 0.0, str(image)) for i in range(n))
    return RouteInput(name, "rb", "trainval", "log", frames, MapContext("no", "2", "arterial"))


SEG = Segment(1, 3, "speed_adapt", "nudge_out", "odd_construction", "low", "cones")
PAID = Usage(6000, 300, 0, 2000)


def test_a_budget_stop_after_an_answer_keeps_the_paid_usage_but_no_state(tmp_path):
    cat = Catalog(tmp_path / "catalog")
    a, b = _route(tmp_path, "a"), _route(tmp_path, "b")
    outcomes = [LabelOutcome("a", "ka", (SEG,), usage=(PAID,)),
                # answered once, invalid, and the budget stopped the re-ask: paid for, not labelled
                LabelOutcome("b", "kb", (), issue="budget spent", issue_kind="budget", transient=True,
                             usage=(PAID,))]
    commit_outcomes(cat, [a, b], outcomes, [], "claude", "claude-sonnet-4-6", "p", "code", commit_key="shard1")
    usage = cat.read_table("label_usage").to_pandas()
    assert sorted(usage.route_id) == ["a", "b"]
    assert usage.dollars.sum() == PAID.dollars("claude-sonnet-4-6", batch=False) * 2
    assert list(current_requests(cat, "claude").route_id) == ["a"]  # b is sent again by the next run
    seg = current_segments(cat, "claude")
    assert list(seg.start_token) == ["a1"] and list(seg.end_token) == ["a3"]


def test_a_retried_commit_appends_nothing_twice(tmp_path):
    cat = Catalog(tmp_path / "catalog")
    a = _route(tmp_path, "a")
    outcome = [LabelOutcome("a", "ka", (SEG,), usage=(PAID,))]
    commit_outcomes(cat, [a], outcome, [], "claude", "claude-sonnet-4-6", "p", "code", commit_key="shard1")
    versions = {t: cat.version(t) for t in ("label_usage", "segments", "label_requests")}
    assert commit_outcomes(cat, [a], outcome, [], "claude", "claude-sonnet-4-6", "p", "code",
                           commit_key="shard1") == {}
    assert {t: cat.version(t) for t in versions} == versions
    assert len(cat.read_table("label_usage").to_pandas()) == 1


def test_a_refusal_is_not_cached_and_invalid_output_is(tmp_path):
    cat = Catalog(tmp_path / "catalog")
    a, b = _route(tmp_path, "a"), _route(tmp_path, "b")
    outcomes = [LabelOutcome("a", "ka", (), issue="403 permission_error", issue_kind="api_error"),
                LabelOutcome("b", "kb", (), issue="invalid answer twice", issue_kind="invalid_output",
                             usage=(PAID, PAID))]
    commit_outcomes(cat, [a, b], outcomes, [], "claude", "claude-sonnet-4-6", "p", "code", commit_key="s")
    state = request_history(cat, "claude").set_index("route_id").outcome.to_dict()
    assert state == {"a": "refused", "b": "flagged"}
    issues = cat.read_table("label_issues").to_pandas().set_index("route_id")
    assert issues.loc["b", "kind"] == "invalid_output" and not issues.loc["a", "transient"]


def test_a_journaled_answer_is_committed_once_whichever_commit_a_kill_stopped(tmp_path, monkeypatch):
    from clap.labeling.journal import AnswerJournal, JournalEntry
    from clap.labeling.store import spent_under

    cat = Catalog(tmp_path / "catalog")
    a, b = _route(tmp_path, "a"), _route(tmp_path, "b")
    model = "claude-sonnet-4-6"
    outcomes = [LabelOutcome("a", "ka", (SEG,), usage=(PAID,), answer_id="1" * 32),
                LabelOutcome("b", "kb", (), usage=(PAID,), answer_id="2" * 32)]
    journal = AnswerJournal(cat, "claude")
    for o in outcomes:
        journal.write(JournalEntry(o, model, "p", "refresh:r1"))
    (tmp_path / "catalog" / "files" / "label_journal" / "claude" / ".3.tmp").write_text("{")  # a write a kill cut
    assert [e.outcome for e in journal.entries()] == outcomes

    real = Catalog.write_table

    def killed_after_usage(self, name, *args, **kwargs):
        if name != "label_usage":
            raise OSError("killed")
        return real(self, name, *args, **kwargs)

    monkeypatch.setattr(Catalog, "write_table", killed_after_usage)
    with pytest.raises(OSError):  # the chunk's commit wrote label_usage, then died
        commit_outcomes(cat, [a, b], outcomes, [], "claude", model, "p", "code", commit_key="shard1",
                        budget_key="refresh:r1")
    monkeypatch.undo()
    # the next run commits what the journal holds (under another commit key): label_usage is not written again
    commit_outcomes(cat, [a, b], [e.outcome for e in journal.entries()], [], "claude", model, "p", "code",
                    budget_key="refresh:r1")
    # nor by the chunk's own commit, retried
    assert commit_outcomes(cat, [a, b], outcomes, [], "claude", model, "p", "code", commit_key="shard1",
                           budget_key="refresh:r1") == {}
    usage = cat.read_table("label_usage").to_pandas()
    assert sorted(usage.route_id) == ["a", "b"] and set(usage.budget_key) == {"refresh:r1"}
    assert spent_under(cat, "refresh:r1") == pytest.approx(2 * PAID.dollars(model, batch=False))
    assert spent_under(cat, "refresh:r2") == 0.0
    assert sorted(current_requests(cat, "claude").route_id) == ["a", "b"]
    assert cat.read_table("segments").num_rows == 1
    journal.discard(["1" * 32, "2" * 32])
    journal.discard(["1" * 32])  # a discard a kill interrupted, done again
    assert journal.entries() == []
