"""Promotion: a candidate pair replaces the current one only where it beats it on held-out hard frames without a
normal-frame regression beyond the tolerance; every decision is recorded with its numbers; a worse or failed run
never changes what is current; rollback walks back one promotion at a time."""

from __future__ import annotations

import pyarrow as pa
import pytest

from clap.catalog import Catalog, Lineage
from clap.errors import ClapError
from clap.promote.decisions import promotions, rollback
from clap.promote.registry import Pair, current_pairs, current_rows, read_rows, record
from clap.promote.rule import PromotionRule, Scores, decide

BACKBONE = "b" * 16
ROADBLOCKS = ("rb-a", "rb-b")


def test_a_pair_that_collides_more_than_the_current_one_is_refused_however_good_its_ade():
    rule = PromotionRule()
    current = Scores(2.0, 1.0, 10, 30, collision_rate=0.025, n_scored=40)
    swerves = decide(Scores(1.0, 0.9, 10, 30, collision_rate=0.05, n_scored=40), current, rule)
    assert not swerves.promote and "collisions on 5.0% of 40 scored frames" in swerves.reason
    assert "2.5%" in swerves.reason
    assert decide(Scores(1.8, 1.0, 10, 30, collision_rate=0.025, n_scored=40), current, rule).promote  # as many
    assert decide(Scores(1.8, 1.0, 10, 30, collision_rate=0.0, n_scored=40), current, rule).promote
    # without annotations there is nothing to compare: ADE alone decides, as before
    assert decide(Scores(1.8, 1.0, 10, 30), Scores(2.0, 1.0, 10, 30), rule).promote


def test_the_rule_wants_better_hard_frames_and_no_normal_regression_beyond_the_tolerance():
    rule = PromotionRule(normal_tolerance=0.02)
    current = Scores(2.0, 1.0, 10, 30)
    assert decide(Scores(1.8, 1.01, 10, 30), current, rule).promote  # -10% hard, +1% normal
    kept = decide(Scores(1.8, 1.05, 10, 30), current, rule)
    assert not kept.promote and "normal ADE 1.050 m" in kept.reason and "+5.0%" in kept.reason
    worse = decide(Scores(2.1, 0.9, 10, 30), current, rule)
    assert not worse.promote and "needs below 2.000 m" in worse.reason
    assert not decide(Scores(2.0, 1.0, 10, 30), current, rule).promote  # a tie is no improvement
    assert not decide(Scores(1.95, 1.0, 10, 30), current, PromotionRule(min_gain=0.05)).promote
    assert decide(Scores(1.85, 1.0, 10, 30), current, PromotionRule(min_gain=0.05)).promote
    assert not decide(Scores(float("nan"), 1.0, 0, 30), Scores(float("nan"), 1.0, 0, 30), rule).promote
    with pytest.raises(ClapError, match="not the same frames"):
        decide(Scores(1.0, 1.0, 9, 30), current, rule)
    with pytest.raises(ClapError, match="normal_tolerance"):
        PromotionRule(normal_tolerance=-0.1)


def _prompts(catalog: Catalog, run: str, seeds=(0,)) -> None:
    """A prompts table holding run ``run`` of method clap: one pair per roadblock and seed (what a training run
    commits; the files need not exist for a fake scorer)."""
    rows = [{"roadblock_id": rb, "method": "clap", "seed": s, "protocol": "test", "m": 4, "n": 4, "layer": 2,
             "readout": "suffix", "backbone_hash": BACKBONE, "partition_version": 1, "partition_source": "oracle",
             "settings_hash": "s", "settings_json": "{}", "n_train_frames": 10, "train_losses_json": "{}",
             "train_seconds": 1.0, "path": f"files/prompt_weights/{run}-{rb}-{s}.safetensors"}
            for rb in ROADBLOCKS for s in seeds]
    catalog.write_table("prompts", pa.Table.from_pylist(rows), Lineage("test", "c", run),
                        replace_where={"protocol": "test", "method": "clap", "partition_source": "oracle"})


class FakeScorer:
    """Held-out scores by the file a pair comes from: ``table[(run or 'frozen', roadblock)]``."""

    def __init__(self, table: dict[tuple[str, str], Scores], fail_on: str | None = None) -> None:
        self.table, self.fail_on, self.calls = table, fail_on, []

    def __call__(self, roadblock_id, partition_version, pairs):
        self.calls.append((roadblock_id, [p.label() for p in pairs]))
        if roadblock_id == self.fail_on:
            raise OSError("the held-out frames could not be read")
        key = lambda p: "frozen" if p.frozen else p.path.rsplit("/", 1)[-1].split("-")[0]  # noqa: E731
        return [self.table[(key(p), roadblock_id)] for p in pairs]


def _promote(cat, scorer, protocol="test", **kw):
    plan = promotions(cat, BACKBONE, "clap", 0, protocol, scorer, **kw)
    record(cat, plan.decisions, "2026-12-18T00:00:00+00:00", "code", plan.seen_version)
    return plan.decisions


def test_promotion_records_every_decision_and_changes_only_what_won(tmp_path):
    cat = Catalog(tmp_path / "cat")
    _prompts(cat, "r1")
    scores = {("frozen", "rb-a"): Scores(3.0, 1.0, 10, 40), ("r1", "rb-a"): Scores(2.4, 1.01, 10, 40),
              ("frozen", "rb-b"): Scores(3.0, 1.0, 8, 20), ("r1", "rb-b"): Scores(2.5, 1.30, 8, 20)}
    decisions = _promote(cat, FakeScorer(scores))
    assert [(d.roadblock_id, d.outcome) for d in decisions] == [("rb-a", "promoted"), ("rb-b", "kept")]
    current = current_pairs(cat, BACKBONE)
    assert current["rb-a"].path.endswith("r1-rb-a-0.safetensors") and current["rb-b"].frozen
    rows = read_rows(cat)
    assert list(rows.sequence) == [0, 1] and list(rows.incumbent_method) == ["frozen", "frozen"]
    assert rows.candidate_hard_ade.tolist() == [2.4, 2.5] and rows.incumbent_hard_ade.tolist() == [3.0, 3.0]
    assert rows.n_hard.tolist() == [10, 8] and "+30.0%" in rows.reason.iloc[1]

    # the same run again (a rerun after a kill, say): rb-a's candidate is current and rb-b's was kept out under this
    # rule, so nothing is decided and no row lands twice; under another rule rb-b is judged again
    again = FakeScorer(scores)
    assert _promote(cat, again) == [] and again.calls == [] and len(read_rows(cat)) == 2
    looser = FakeScorer(scores)
    assert [d.outcome for d in _promote(cat, looser, rule=PromotionRule(normal_tolerance=0.5))] == ["promoted"]
    assert [c[0] for c in looser.calls] == ["rb-b"]
    back = rollback(cat, BACKBONE, "rb-b")  # and back to frozen, for what follows
    record(cat, back.decisions, "2026-12-18T00:00:00+00:00", "code", back.seen_version)

    # a newer run is judged against what is current, on the same frames: worse on rb-a, so rb-a keeps r1
    _prompts(cat, "r2")
    scores.update({("r1", "rb-b"): Scores(2.5, 1.3, 8, 20), ("r2", "rb-a"): Scores(2.6, 0.9, 10, 40),
                   ("r2", "rb-b"): Scores(2.0, 1.0, 8, 20)})
    scorer = FakeScorer(scores)
    decisions = _promote(cat, scorer)
    assert [(d.roadblock_id, d.outcome) for d in decisions] == [("rb-a", "kept"), ("rb-b", "promoted")]
    assert scorer.calls[0] == ("rb-a", ["clap seed 0 (r2-rb-a-0)", "clap seed 0 (r1-rb-a-0)"])
    current = current_pairs(cat, BACKBONE)
    assert current["rb-a"].path.endswith("r1-rb-a-0.safetensors")
    assert current["rb-b"].path.endswith("r2-rb-b-0.safetensors")
    shown = current_rows(cat).set_index("roadblock_id")
    assert shown.loc["rb-b", "by"] == "promoted" and shown.loc["rb-b", "hard_ade"] == 2.0


def test_a_run_that_fails_part_way_changes_nothing(tmp_path):
    cat = Catalog(tmp_path / "cat")
    _prompts(cat, "r1")
    scores = {(k, rb): Scores(2.0 if k == "r1" else 3.0, 1.0, 5, 5) for k in ("r1", "frozen") for rb in ROADBLOCKS}
    with pytest.raises(OSError):
        _promote(cat, FakeScorer(scores, fail_on="rb-b"))
    assert cat.version("prompt_registry") is None and current_pairs(cat, BACKBONE) == {}


def test_rollback_walks_back_one_promotion_at_a_time_down_to_the_frozen_planner(tmp_path):
    cat = Catalog(tmp_path / "cat")
    scores = {("frozen", rb): Scores(3.0, 1.0, 5, 5) for rb in ROADBLOCKS}
    for run, hard in (("r1", 2.5), ("r2", 2.0)):
        _prompts(cat, run)
        scores.update({(run, rb): Scores(hard, 1.0, 5, 5) for rb in ROADBLOCKS})
        # r2 is judged against r1 (current by then)
        _promote(cat, FakeScorer(scores), roadblocks=["rb-a"])
    assert current_pairs(cat, BACKBONE)["rb-a"].path.endswith("r2-rb-a-0.safetensors")
    first = rollback(cat, BACKBONE, "rb-a")
    assert first.decisions[0].reason == "rolled back from clap seed 0 (r2-rb-a-0) to clap seed 0 (r1-rb-a-0)"
    record(cat, first.decisions, "2026-12-18T01:00:00+00:00", "code", first.seen_version)
    assert current_pairs(cat, BACKBONE)["rb-a"].path.endswith("r1-rb-a-0.safetensors")
    second = rollback(cat, BACKBONE, "rb-a")
    record(cat, second.decisions, "2026-12-18T02:00:00+00:00", "code", second.seen_version)
    assert current_pairs(cat, BACKBONE)["rb-a"] == Pair()
    with pytest.raises(ClapError, match="nothing to roll back: roadblock rb-a runs the frozen planner"):
        rollback(cat, BACKBONE, "rb-a")
    with pytest.raises(ClapError, match="nothing to roll back"):
        rollback(cat, BACKBONE, "rb-b")
    assert read_rows(cat).outcome.tolist() == ["promoted", "promoted", "rolled_back", "rolled_back"]


def test_candidates_that_do_not_exist_are_named(tmp_path):
    cat = Catalog(tmp_path / "cat")
    with pytest.raises(ClapError, match="no prompts table"):
        promotions(cat, BACKBONE, "clap", 0, "test", FakeScorer({}))
    _prompts(cat, "r1")
    with pytest.raises(ClapError, match="no test-protocol prompts of method 'soft_prompt'.*it has clap"):
        promotions(cat, BACKBONE, "soft_prompt", 0, "test", FakeScorer({}))
    with pytest.raises(ClapError, match="has no prompts of seed 3; it has seeds 0"):
        promotions(cat, BACKBONE, "clap", 3, "test", FakeScorer({}))
    with pytest.raises(ClapError, match="no prompts for roadblock.*rb-z"):
        promotions(cat, BACKBONE, "clap", 0, "test", FakeScorer({}), roadblocks=["rb-z"])


def test_decisions_made_against_a_registry_that_moved_are_refused_and_a_retried_record_writes_once(tmp_path):
    cat = Catalog(tmp_path / "cat")
    _prompts(cat, "r1")
    scores = {(k, rb): Scores(2.0 if k == "r1" else 3.0, 1.0, 5, 5) for k in ("r1", "frozen") for rb in ROADBLOCKS}
    early = promotions(cat, BACKBONE, "clap", 0, "test", FakeScorer(scores), roadblocks=["rb-a"])
    late = promotions(cat, BACKBONE, "clap", 0, "test", FakeScorer(scores), roadblocks=["rb-a"])
    version = record(cat, early.decisions, "2026-12-18T00:00:00+00:00", "code", early.seen_version)
    # the same decisions again (a retry after a commit whose answer was lost): the commit that holds them
    assert record(cat, early.decisions, "2026-12-18T00:00:05+00:00", "code", early.seen_version) == version
    assert len(read_rows(cat)) == 1
    # another run decided against the registry as it was before: it judged rb-a against frozen, not r1
    with pytest.raises(ClapError, match="prompt_registry moved from no table to v0 .* nothing recorded"):
        record(cat, late.decisions + [late.decisions[0]], "2026-12-18T00:01:00+00:00", "code", late.seen_version)
    assert len(read_rows(cat)) == 1 and current_pairs(cat, BACKBONE)["rb-a"].protocol == "test"


def test_the_held_out_traversal_cannot_judge_a_pair_that_trained_on_it(tmp_path):
    """A pair promoted under the test protocol trained on every trainval frame; scoring it on the validation
    protocol's held-out traversal would flatter it."""
    cat = Catalog(tmp_path / "cat")
    _prompts(cat, "r1")
    scores = {(k, rb): Scores(2.0 if k == "r1" else 3.0, 1.0, 5, 5) for k in ("r1", "frozen") for rb in ROADBLOCKS}
    _promote(cat, FakeScorer(scores), roadblocks=["rb-a"])
    rows = [{"roadblock_id": rb, "method": "clap", "seed": 0, "protocol": "validation", "m": 4, "n": 4, "layer": 2,
             "readout": "suffix", "backbone_hash": BACKBONE, "partition_version": 1, "partition_source": "oracle",
             "settings_hash": "s", "settings_json": "{}", "n_train_frames": 10, "train_losses_json": "{}",
             "train_seconds": 1.0, "path": f"files/prompt_weights/v1-{rb}-0.safetensors"} for rb in ROADBLOCKS]
    cat.write_table("prompts", pa.Table.from_pylist(rows), Lineage("test", "c", "v1"),
                    replace_where={"protocol": "validation", "method": "clap", "partition_source": "oracle"})
    scores.update({("v1", rb): Scores(1.5, 1.0, 5, 5) for rb in ROADBLOCKS})
    with pytest.raises(ClapError, match="rb-a: the current pair .* trained under the test protocol"):
        _promote(cat, FakeScorer(scores), protocol="validation")
    # rb-b runs the frozen planner, which trained on nothing here: the traversal can judge against it
    assert [d.outcome for d in _promote(cat, FakeScorer(scores), protocol="validation", roadblocks=["rb-b"])] == \
        ["promoted"]


def test_a_current_pair_without_a_usable_score_is_never_replaced():
    rule = PromotionRule()
    assert not decide(Scores(1.0, 1.0, 5, 5), Scores(0.0, 1.0, 5, 5), rule).promote
    assert not decide(Scores(1.0, 1.0, 5, 5), Scores(float("nan"), 1.0, 5, 5), rule).promote
    assert not decide(Scores(1.0, 1.0, 5, 5), Scores(2.0, 0.0, 5, 5), rule).promote
    assert decide(Scores(1.0, float("nan"), 5, 0), Scores(2.0, float("nan"), 5, 0), rule).promote
