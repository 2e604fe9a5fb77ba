"""The ``prompt_registry`` table: every promotion decision and rollback, appended, never rewritten.

What is current for a (roadblock, backbone) is replayed from its rows in order: a promotion pushes the candidate, a
rollback pops back to the pair before it, a decision that kept the current pair changes nothing. With no row (or
everything rolled back) the roadblock runs the frozen planner. Rows carry the pair's file, method, seed and layer,
so a pair stays usable after the ``prompts`` table has moved on to newer runs (its files are content-addressed and
never deleted).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import pandas as pd
import pyarrow as pa

from clap.catalog import Catalog, Lineage
from clap.errors import ClapError
from clap.hashing import stable_hash

TABLE = "prompt_registry"
FROZEN = "frozen"


@dataclass(frozen=True, slots=True)
class Pair:
    """A deployable prompt pair, or the frozen planner (``path`` None)."""

    path: str | None = None  # the safetensors file, relative to the catalog root
    method: str = FROZEN
    seed: int | None = None
    layer: int | None = None
    protocol: str | None = None  # what it trained under (test: every trainval frame; validation: the train role)

    @property
    def frozen(self) -> bool:
        return self.path is None

    def label(self) -> str:
        stem = self.path.rsplit("/", 1)[-1].split(".")[0] if self.path else ""
        return FROZEN if self.frozen else f"{self.method} seed {self.seed} ({stem[:12]})"


def pair_of(row, prefix: str) -> Pair:
    """The ``candidate`` or ``incumbent`` pair of a table row."""
    path = getattr(row, f"{prefix}_path")
    if path is None or (isinstance(path, float) and math.isnan(path)):
        return Pair()
    seed, layer = getattr(row, f"{prefix}_seed"), getattr(row, f"{prefix}_layer")
    # the row's protocol is its candidate's (what a promotion judged); an incumbent's is on the row that promoted it
    protocol = row.protocol if prefix == "candidate" else None
    return Pair(path, getattr(row, f"{prefix}_method"), int(seed), int(layer),
                None if protocol is None or protocol != protocol else str(protocol))


def read_rows(catalog: Catalog, backbone_hash: str | None = None) -> pd.DataFrame:
    """Every decision, oldest first (of one backbone when given)."""
    if catalog.version(TABLE) is None:
        return pd.DataFrame(columns=list(catalog.spec.get(TABLE).column_names))
    rows = catalog.read_table(TABLE).to_pandas()
    if backbone_hash is not None:
        rows = rows[rows.backbone_hash == backbone_hash]
    return rows.sort_values("sequence", kind="stable").reset_index(drop=True)


def stacks(rows: pd.DataFrame) -> dict[tuple[str, str], list[Pair]]:
    """(roadblock, backbone) -> the promoted pairs still in effect, oldest first (the last one is current)."""
    out: dict[tuple[str, str], list[Pair]] = {}
    for row in rows.itertuples(index=False):
        stack = out.setdefault((row.roadblock_id, row.backbone_hash), [])
        if row.outcome == "promoted":
            stack.append(pair_of(row, "candidate"))
        elif row.outcome == "rolled_back" and stack:
            stack.pop()
    return out


def current_pairs(catalog: Catalog, backbone_hash: str) -> dict[str, Pair]:
    """Roadblock -> the pair its vehicles use now, for every roadblock with a decision (the rest: frozen)."""
    return current_of(read_rows(catalog, backbone_hash), backbone_hash)


def current_of(rows: pd.DataFrame, backbone_hash: str) -> dict[str, Pair]:
    """``current_pairs`` of decision rows already read."""
    return {rb: (stack[-1] if stack else Pair()) for (rb, bb), stack in stacks(rows).items() if bb == backbone_hash}


def current_rows(catalog: Catalog, backbone_hash: str | None = None) -> pd.DataFrame:
    """One row per (roadblock, backbone): the current pair and the decision that made it current."""
    rows = read_rows(catalog, backbone_hash)
    if rows.empty:
        return rows
    out = []
    for (rb, bb), stack in sorted(stacks(rows).items()):
        mine = rows[(rows.roadblock_id == rb) & (rows.backbone_hash == bb)]
        changes = mine[mine.outcome.isin(["promoted", "rolled_back"])]
        last = (changes if not changes.empty else mine).iloc[-1]
        pair = stack[-1] if stack else Pair()
        out.append({"roadblock_id": rb, "backbone_hash": bb, "current": pair.label(), "method": pair.method,
                    "seed": pair.seed, "path": pair.path, "protocol": pair.protocol, "since": last.decided_at,
                    "by": last.outcome,
                    "hard_ade": float(last.candidate_hard_ade) if last.outcome == "promoted" else None,
                    "decisions": int(len(mine))})
    return pd.DataFrame(out, dtype=object)


@dataclass(frozen=True, slots=True)
class Decision:
    """One row of the table (scores None for a rollback)."""

    roadblock_id: str
    backbone_hash: str
    action: str  # promote | rollback
    outcome: str  # promoted | kept | rolled_back
    candidate: Pair
    incumbent: Pair
    reason: str
    protocol: str | None = None
    split: str | None = None
    partition_version: int | None = None
    partition_source: str | None = None
    candidate_hard_ade: float | None = None
    incumbent_hard_ade: float | None = None
    candidate_normal_ade: float | None = None
    incumbent_normal_ade: float | None = None
    n_hard: int | None = None
    n_normal: int | None = None
    min_gain: float | None = None
    normal_tolerance: float | None = None


def record(catalog: Catalog, decisions: list[Decision], decided_at: str, code: str,
           seen_version: int | None) -> int | None:
    """Append ``decisions`` in one commit; returns the new version (None when there is nothing to record).

    ``seen_version`` is the table's version the decisions were made against: if another promotion or rollback
    committed since, the decisions may judge against a pair that is no longer current, and nothing is written. The
    same decisions recorded twice (a retry after a commit whose answer was lost) are written once."""
    if not decisions:
        return None
    rows = [_row(d) for d in decisions]
    key = stable_hash(rows, seen_version, length=32)
    now = catalog.version(TABLE)
    if now is not None:
        last = catalog.history(TABLE)[0]  # newest first
        if last.lineage is not None and last.lineage.content_key == key:
            return last.version
    if now != seen_version:
        raise ClapError(f"prompt_registry moved from {_v(seen_version)} to {_v(now)} while these decisions were "
                        "made (another promotion or rollback); nothing recorded: run it again")
    previous = read_rows(catalog)
    start = int(previous.sequence.max()) + 1 if not previous.empty else 0
    for i, row in enumerate(rows):
        row.update(sequence=start + i, decided_at=decided_at)
    lineage = Lineage(producer="clap.promote.registry.record", code_version=code, config_hash=key,
                      inputs={TABLE: seen_version, "prompts": catalog.version("prompts")}, content_key=key,
                      extra={"decisions": len(rows)})
    return catalog.write_table(TABLE, pa.Table.from_pylist(rows), lineage, mode="append")


def _v(version: int | None) -> str:
    return "no table" if version is None else f"v{version}"


def _row(d: Decision) -> dict:
    fields = asdict(d)
    cand, inc = fields.pop("candidate"), fields.pop("incumbent")
    for pair in (cand, inc):
        pair.pop("protocol")  # the row's own protocol column says what the candidate trained under
    return {**fields, **{f"candidate_{k}": v for k, v in cand.items()},
            **{f"incumbent_{k}": v for k, v in inc.items()}}
