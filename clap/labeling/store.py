"""The labeling tables: a chunk's outcomes staged as one file, committed to ``label_requests``, ``segments``,
``label_issues`` and ``label_usage``, and read back as each route's current state.

Every table is appended to, never rewritten: a route's state is its newest ``label_requests`` row, and its
segments and issues are the rows of that row's request key. Appending keeps a chunk's commit small however many
routes came before it, and keeps every earlier labeling in the table's history.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from datetime import datetime, timezone

import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as pads

from clap.catalog import Catalog, FileRef, Lineage
from clap.labeling.base import LabelOutcome
from clap.labeling.cost import Usage
from clap.labeling.routes import RouteInput
from clap.labeling.segments import Segment

# a route labelled or flagged (invalid twice) under an unchanged key is never sent again; a refusal (400/403/404/413:
# often the account's or the gateway's, not the route's) and a transient failure cost nothing and are sent again
CACHED_OUTCOMES = ("labelled", "flagged")


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="microseconds")


def outcome_state(outcome: LabelOutcome) -> str:
    if outcome.issue is None:
        return "labelled"
    if outcome.transient:
        return "failed"
    return "flagged" if outcome.issue_kind in ("invalid_output", "invalid_input") else "refused"


def outcome_to_json(outcome: LabelOutcome) -> dict:
    return {**asdict(outcome), "segments": [asdict(s) for s in outcome.segments],
            "usage": [asdict(u) for u in outcome.usage]}


def outcome_from_json(row: dict) -> LabelOutcome:
    row = dict(row)
    row["segments"] = tuple(Segment(**s) for s in row["segments"])
    row["usage"] = tuple(Usage(**u) for u in row["usage"])
    return LabelOutcome(**row)


def stage_outcomes(catalog: Catalog, outcomes: Sequence[LabelOutcome]) -> FileRef:
    """One chunk's outcomes as a content-addressed JSON file: paid answers survive a failed commit."""
    rows = [outcome_to_json(o) for o in outcomes]
    return catalog.put_file("label_shards", json.dumps(rows, sort_keys=True).encode(), "json")


def read_staged(catalog: Catalog, ref: FileRef) -> list[LabelOutcome]:
    return [outcome_from_json(row) for row in json.loads(catalog.read_file(ref))]


def spent_under(catalog: Catalog, budget_key: str) -> float:
    """Dollars of every answer committed under ``budget_key`` (label_usage), whichever run committed it."""
    if catalog.version("label_usage") is None:
        return 0.0
    usage = catalog.read_table("label_usage", columns=["budget_key", "dollars"],
                               filter=pads.field("budget_key") == budget_key)
    return float(pc.sum(usage.column("dollars")).as_py() or 0.0)


def request_history(catalog: Catalog, labeler: str) -> pd.DataFrame:
    """Every ``label_requests`` row of ``labeler``, oldest first (empty when it never labelled)."""
    if catalog.version("label_requests") is None:
        return pd.DataFrame(columns=["route_id", "request_key", "outcome", "n_segments", "triage_delta",
                                     "backbone_hash", "recorded_at"])
    df = catalog.read_table("label_requests", filter=pads.field("labeler") == labeler).to_pandas()
    return df.sort_values("recorded_at", kind="stable").reset_index(drop=True)


def current_requests(catalog: Catalog, labeler: str) -> pd.DataFrame:
    """Each route's newest ``label_requests`` row for ``labeler`` (empty when it never labelled)."""
    return request_history(catalog, labeler).drop_duplicates("route_id", keep="last").reset_index(drop=True)


def _current(catalog: Catalog, table: str, labeler: str) -> pd.DataFrame:
    if catalog.version(table) is None:
        return pd.DataFrame()
    df = catalog.read_table(table, filter=pads.field("labeler") == labeler).to_pandas()
    state = current_requests(catalog, labeler)
    return df.merge(state[["route_id", "request_key"]], on=["route_id", "request_key"]).reset_index(drop=True)


def current_segments(catalog: Catalog, labeler: str) -> pd.DataFrame:
    """The segments of every route's current labeling (validation reads these)."""
    df = _current(catalog, "segments", labeler)
    return df.sort_values(["route_id", "segment_index"]).reset_index(drop=True) if not df.empty else df


@dataclass(frozen=True, slots=True)
class TriageMark:
    """Why routes were not sent: the delta and the planner triage judged them with."""

    delta: float
    backbone_hash: str


def commit_outcomes(catalog: Catalog, routes: Iterable[RouteInput], outcomes: Sequence[LabelOutcome],
                    triaged: Sequence[RouteInput], labeler: str, model: str, instructions_hash: str, code: str,
                    keys: dict[str, str] | None = None, triage: TriageMark | None = None,
                    restored: Sequence[tuple[RouteInput, str, int]] = (), commit_key: str = "",
                    budget_key: str | None = None, staged: tuple[str, ...] = ()) -> dict[str, int]:
    """Append one chunk's rows; ``label_requests`` last, so a crash before it leaves the chunk's routes unmarked.

    ``restored``: (route, outcome, n_segments) of routes whose unchanged request was answered before a newer one
    replaced it: their state points back to that answer, nothing is sent. ``commit_key`` (the staged shard's
    digest) makes each table's append idempotent: a retried commit skips the tables it already wrote. An outcome
    with an ``answer_id`` (a journaled answer) is written to a table only if no commit of that table lists its id,
    so an answer is committed once whichever commit, complete or killed half-way, wrote it first.
    ``budget_key``: the budget its usage rows are charged to. ``staged``: the shard's path, for the lineage.
    """
    by_id = {r.route_id: r for r in routes}
    at = _now()
    # (answer id, row) per table: the id is "" for rows of no journaled answer
    seg_rows, issue_rows, usage_rows, request_rows = [], [], [], []
    for o in outcomes:
        route = by_id[o.route_id]
        aid = o.answer_id
        for attempt, u in enumerate(o.usage):  # paid, whatever became of the route: a budget stop after an answer too
            usage_rows.append((aid, {"route_id": route.route_id, "labeler": labeler, "model": model,
                                     "request_key": o.request_key, "attempt": attempt, "batch": o.batch,
                                     "input_tokens": u.input_tokens, "output_tokens": u.output_tokens,
                                     "cache_creation_input_tokens": u.cache_creation_input_tokens,
                                     "cache_read_input_tokens": u.cache_read_input_tokens,
                                     "dollars": u.dollars(model, o.batch), "budget_key": budget_key,
                                     "recorded_at": at}))
        if o.issue_kind == "budget":
            continue  # not (fully) sent: no state, the next run sends it
        for k, s in enumerate(o.segments):
            seg_rows.append((aid, {"route_id": route.route_id, "roadblock_id": route.roadblock_id,
                                   "split": route.split, "segment_index": k, "start_frame": s.start_frame,
                                   "end_frame": s.end_frame, "start_token": route.tokens[s.start_frame],
                                   "end_token": route.tokens[s.end_frame], "longitudinal": s.longitudinal,
                                   "lateral": s.lateral, "component": s.component, "uncertainty": s.uncertainty,
                                   "reasoning": s.reasoning, "labeler": labeler, "model": model,
                                   "instructions_hash": instructions_hash, "request_key": o.request_key}))
        if o.issue is not None:
            issue_rows.append((aid, {"route_id": route.route_id, "roadblock_id": route.roadblock_id,
                                     "split": route.split, "labeler": labeler, "model": model,
                                     "request_key": o.request_key, "kind": o.issue_kind or "api_error",
                                     "transient": o.transient, "reason": o.issue, "recorded_at": at}))
        request_rows.append((aid, _request_row(route, labeler, model, instructions_hash, o.request_key, outcome_state(o),
                                               len(o.segments), at)))
    for route in triaged:
        row = _request_row(route, labeler, model, instructions_hash, (keys or {}).get(route.route_id, ""), "triaged", 0,
                           at)
        if triage is not None:
            row.update(triage_delta=triage.delta, backbone_hash=triage.backbone_hash)
        request_rows.append(("", row))
    for route, outcome, n_segments in restored:
        request_rows.append(("", _request_row(route, labeler, model, instructions_hash, (keys or {})[route.route_id],
                                              outcome, n_segments, at)))
    journaled = any(o.answer_id for o in outcomes)
    versions = {}
    for table, tagged in (("label_usage", usage_rows), ("segments", seg_rows), ("label_issues", issue_rows),
                          ("label_requests", request_rows)):
        if not tagged:
            continue
        key = f"{table}:{commit_key}" if commit_key else ""
        keys_done, answers_done = _written(catalog, table) if key or journaled else (set(), set())
        if key and key in keys_done:
            continue  # written by an earlier try of this commit
        tagged = [(aid, row) for aid, row in tagged if not aid or aid not in answers_done]
        if not tagged:
            continue  # every answer was written by an earlier commit that a kill stopped before the journal's discard
        answers = sorted({aid for aid, _ in tagged if aid})
        lineage = Lineage(producer="tasks.labeling.commit_labels", code_version=code, config_hash=instructions_hash,
                          instruction_hashes={"labeling": instructions_hash}, content_key=key, staged=staged,
                          extra={"labeler": labeler, "model": model, **({"answers": answers} if answers else {})})
        versions[table] = catalog.write_table(table, pa.Table.from_pylist([row for _, row in tagged]), lineage,
                                              mode="append")
    return versions


def _written(catalog: Catalog, table: str) -> tuple[set[str], set[str]]:
    """(content keys, journaled answer ids) of every commit of ``table``."""
    if catalog.version(table) is None:
        return set(), set()
    keys, answers = set(), set()
    for record in catalog.history(table):
        if record.lineage is not None:
            keys.add(record.lineage.content_key)
            answers.update(record.lineage.extra.get("answers", ()))
    return keys, answers


def _request_row(route: RouteInput, labeler: str, model: str, instructions_hash: str, key: str, outcome: str,
                 n_segments: int, at: str) -> dict:
    return {"route_id": route.route_id, "roadblock_id": route.roadblock_id, "split": route.split,
            "labeler": labeler, "model": model, "instructions_hash": instructions_hash, "request_key": key,
            "outcome": outcome, "n_segments": n_segments, "triage_delta": None, "backbone_hash": None,
            "recorded_at": at}
