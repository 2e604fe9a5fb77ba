"""Promotion and rollback as decisions: which rows to append to ``prompt_registry`` (recording them is the caller's
one commit, so a run that fails half-way changes nothing)."""

from __future__ import annotations

import pandas as pd

import dataclasses
from dataclasses import dataclass

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.partition.frames import eval_split
from clap.promote.registry import TABLE, Decision, Pair, current_of, pair_of, read_rows, stacks
from clap.promote.rule import PromotionRule, decide
from clap.promote.score import PairScorer

MERGED = "__merged__"


@dataclass(frozen=True, slots=True)
class Plan:
    decisions: list[Decision]
    seen_version: int | None  # the prompt_registry version they were made against (record refuses if it moved)


def candidate_pairs(catalog: Catalog, backbone_hash: str, method: str, seed: int, protocol: str,
                    source: str = "oracle") -> dict[str, tuple[Pair, int]]:
    """Roadblock -> (the newest trained pair of ``method`` and ``seed``, the partition version it trained on)."""
    if catalog.version("prompts") is None:
        raise ClapError(f"no prompts table in the catalog at {catalog.root}; run `clap prompts train` first")
    rows = catalog.read_table("prompts").to_pandas()
    mine = rows[(rows.backbone_hash == backbone_hash) & (rows.method == method) & (rows.protocol == protocol)
                & (rows.partition_source == source) & (rows.roadblock_id != MERGED)]
    if mine.empty:
        have = sorted(set(rows[rows.backbone_hash == backbone_hash].method))
        raise ClapError(f"no {protocol}-protocol prompts of method {method!r} (partition {source!r}) for backbone "
                        f"{backbone_hash} in the prompts table; it has {', '.join(have) or 'none'}")
    seeded = mine[mine.seed == seed]
    if seeded.empty:
        raise ClapError(f"method {method!r} has no prompts of seed {seed}; it has seeds "
                        f"{', '.join(map(str, sorted(set(mine.seed))))}")
    return {r.roadblock_id: (Pair(r.path, r.method, int(r.seed), int(r.layer)), int(r.partition_version))
            for r in seeded.itertuples(index=False)}


def promotions(catalog: Catalog, backbone_hash: str, method: str, seed: int, protocol: str, scorer: PairScorer,
               rule: PromotionRule = PromotionRule(), source: str = "oracle",
               roadblocks: list[str] | None = None) -> Plan:
    """One decision per roadblock whose candidate is not already current: the candidate and the current pair scored
    on the same held-out frames, then the rule."""
    seen = catalog.version(TABLE)
    found = candidate_pairs(catalog, backbone_hash, method, seed, protocol, source)
    if roadblocks is not None:
        unknown = sorted(set(roadblocks) - set(found))
        if unknown:
            raise ClapError(f"method {method!r} seed {seed} has no prompts for roadblock(s) {', '.join(unknown)}; "
                            f"it has {', '.join(sorted(found))}")
        found = {rb: found[rb] for rb in roadblocks}
    rows = read_rows(catalog, backbone_hash)
    current = current_of(rows, backbone_hash)
    last = {row.roadblock_id: row for row in rows.itertuples(index=False)}  # oldest first: the newest wins
    out = []
    for rb, (candidate, version) in sorted(found.items()):
        incumbent = current.get(rb, Pair())
        if incumbent.path == candidate.path:
            continue  # promoting what is current decides nothing
        if _judged_already(last.get(rb), candidate, incumbent, protocol, source, rule):
            continue  # kept against this incumbent under this rule: a rerun (after a kill) would only repeat it
        if protocol == "validation" and incumbent.protocol == "test":
            # it trained on every trainval frame, the held-out traversal among them: scored there it looks better
            # than it is, and honest candidates would be kept out
            raise ClapError(f"roadblock {rb}: the current pair ({incumbent.label()}) trained under the test protocol, "
                            "on every trainval frame, so the held-out traversal cannot judge it; promote with "
                            f"--protocol test, or roll {rb} back first")
        cand, inc = scorer(rb, version, [candidate, incumbent])
        verdict = decide(cand, inc, rule)
        out.append(Decision(rb, backbone_hash, "promote", "promoted" if verdict.promote else "kept",
                            dataclasses.replace(candidate, protocol=protocol), incumbent, verdict.reason, protocol,
                            eval_split(protocol), version, source, cand.hard_ade, inc.hard_ade, cand.normal_ade,
                            inc.normal_ade, cand.n_hard, cand.n_normal, rule.min_gain, rule.normal_tolerance))
    return Plan(out, seen)


def _judged_already(row: object | None, candidate: Pair, incumbent: Pair, protocol: str, source: str,
                    rule: PromotionRule) -> bool:
    """Whether the newest decision kept ``incumbent`` over this very candidate, judged the same way."""
    return (row is not None and row.outcome == "kept" and pair_of(row, "candidate").path == candidate.path
            and pair_of(row, "incumbent").path == incumbent.path and row.protocol == protocol
            and row.partition_source == source and row.min_gain == rule.min_gain
            and row.normal_tolerance == rule.normal_tolerance)


def rollback(catalog: Catalog, backbone_hash: str, roadblock_id: str) -> Plan:
    """Back to the pair that was current before the last promotion still in effect (the frozen planner when there
    was none)."""
    seen = catalog.version(TABLE)
    stack = stacks(read_rows(catalog, backbone_hash)).get((roadblock_id, backbone_hash), [])
    if not stack:
        raise ClapError(f"nothing to roll back: roadblock {roadblock_id} runs the frozen planner on backbone "
                        f"{backbone_hash}")
    undone, back_to = stack[-1], (stack[-2] if len(stack) > 1 else Pair())
    # as in every row, the candidate is what is current after the decision and the incumbent what was before
    return Plan([Decision(roadblock_id, backbone_hash, "rollback", "rolled_back", back_to, undone,
                          f"rolled back from {undone.label()} to {back_to.label()}")], seen)


def history(catalog: Catalog, backbone_hash: str | None = None, roadblock_id: str | None = None) -> pd.DataFrame:
    rows = read_rows(catalog, backbone_hash)
    return rows[rows.roadblock_id == roadblock_id] if roadblock_id is not None else rows
