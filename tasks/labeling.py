"""Prefect tasks of route labeling: plan (cache and triage), one task per route chunk that sends, journals and
stages the answers, one commit per chunk, the batch-API run, finishing batch runs an earlier run left pending, and
committing the answers an earlier sync run journaled but never committed."""

from __future__ import annotations

from dataclasses import dataclass

from prefect import task

from clap.catalog import Catalog, FileRef
from clap.errors import ClapError
from clap.labeling.base import Budget, LabelOutcome
from clap.labeling.labelers import LabelerSpec, load_instructions, make_labeler
from clap.labeling.journal import AnswerJournal, Recovered, commit_journal, journaling
from clap.labeling.plan import CostEstimate, LabelPlan, estimate_cost, plan_labels
from clap.labeling.routes import RouteInput, read_route_inputs
from clap.labeling.store import (TriageMark, commit_outcomes, read_staged, request_history, spent_under,
                                 stage_outcomes)
from clap.labeling.triage import frozen_ade
from clap.navsim.map_context import read_map_context
from clap.version import code_version
from tasks.policy import retry_on_io_error


def _code() -> str:
    return code_version(__name__)


@dataclass(frozen=True, slots=True)
class LabelingPlan:
    plan: LabelPlan
    model: str
    instructions_hash: str
    triage: TriageMark
    to_send: CostEstimate  # what the routes to send cost
    saved_by_triage: CostEstimate  # what sending the triaged routes would have cost
    saved_by_cache: CostEstimate  # what sending the cached routes again would have cost
    n_routes: int


def _routes(catalog: Catalog, splits: tuple[str, ...], map_file: str | None,
            route_ids: set[str] | None = None) -> list[RouteInput]:
    return read_route_inputs(catalog, splits, read_map_context(map_file), route_ids)


def _measured_output_tokens(catalog: Catalog, labeler: str) -> float | None:
    """Mean output tokens of this labeler's answers so far (a better estimate than the setting once known)."""
    if catalog.version("label_usage") is None:
        return None
    usage = catalog.read_table("label_usage", columns=["labeler", "output_tokens"]).to_pandas()
    usage = usage[usage.labeler == labeler]
    return float(usage.output_tokens.mean()) if len(usage) else None


class _ClaudeKeys:
    """The Claude labeler's request keys without building a client (a dry run needs no API key)."""

    def __init__(self, spec: LabelerSpec, instructions) -> None:
        self.spec, self.instructions = spec, instructions

    def request_key(self, route: RouteInput) -> str:
        from clap.labeling.request import request_key

        return request_key(route, self.spec.settings, self.instructions)


@task(retries=2, retry_delay_seconds=2, retry_condition_fn=retry_on_io_error)
def plan_labeling(catalog_root: str, spec: LabelerSpec, splits: tuple[str, ...], backbone_hash: str,
                  map_file: str | None) -> LabelingPlan:
    # not cached: the plan reads the labeling tables' current state, which is what decides what to send
    cat = Catalog(catalog_root)
    routes = _routes(cat, splits, map_file)
    labeler = make_labeler(spec) if spec.kind == "kinematic" else None
    instructions = load_instructions(spec)
    keyer = labeler if labeler is not None else _ClaudeKeys(spec, instructions)
    delta = spec.settings.triage_delta
    plan = plan_labels(routes, keyer, frozen_ade(cat, backbone_hash, splits), delta, request_history(cat, spec.kind))
    by_id = {r.route_id: r for r in routes}
    out_tokens = _measured_output_tokens(cat, spec.kind)

    def cost(ids) -> CostEstimate:
        return estimate_cost([by_id[i] for i in ids], instructions, spec.settings, out_tokens)

    model = labeler.model if labeler is not None else spec.settings.model
    return LabelingPlan(plan, model, instructions.hash, TriageMark(delta, backbone_hash), cost(plan.send),
                        cost(plan.triaged), cost(plan.cached), len(routes))


@dataclass(frozen=True, slots=True)
class ChunkResult:
    staged: FileRef | None
    dollars: float
    sent: int
    budget_stopped: int  # routes left unsent because the budget was spent
    failed: int  # transient failures (sent again by the next run)
    flagged: int  # invalid twice, an unreadable input, or refused by the API
    error: str | None = None  # why the chunk stopped early: its finished answers are staged all the same
    batches_read: tuple[tuple[str, str], ...] = ()  # (run key, batch id) to mark collected once committed


def _summarise(catalog: Catalog, outcomes: list[LabelOutcome], model: str, error: str | None = None,
               batches_read: tuple[tuple[str, str], ...] = ()) -> ChunkResult:
    dollars = sum(u.dollars(model, o.batch) for o in outcomes for u in o.usage)
    return ChunkResult(stage_outcomes(catalog, outcomes) if outcomes else None, dollars,
                       sum(o.issue_kind != "budget" for o in outcomes),
                       sum(o.issue_kind == "budget" for o in outcomes),
                       sum(o.transient and o.issue_kind != "budget" for o in outcomes),
                       sum(o.issue is not None and not o.transient for o in outcomes), error, batches_read)


def _close(labeler) -> None:
    """Close the SDK client a labeler built, so its pooled sockets do not outlive the task."""
    client = getattr(labeler, "client", None)
    if client is not None:
        client.close()


# No Prefect retries and no result cache: a chunk's requests are paid for, the SDK already retried what is
# transient, and the label_requests table (committed after every chunk) is what keeps a rerun from paying twice;
# between two commits the journal does (clap/labeling/journal.py).
# A failure part-way (a 401) still stages every answer that came back, for the flow to commit before it stops.
@task(task_run_name="label-{spec.kind}-chunk{index}")
def label_chunk(catalog_root: str, spec: LabelerSpec, route_ids: tuple[str, ...], splits: tuple[str, ...],
                map_file: str | None, budget_left_usd: float | None, index: int,
                budget_key: str | None = None) -> ChunkResult:
    cat = Catalog(catalog_root)
    routes = _routes(cat, splits, map_file, set(route_ids))
    labeler = make_labeler(spec)
    finished: list[LabelOutcome] = []
    try:
        # a paying labeler's every answer is durable before its worker sends anything else
        keep = finished.append if spec.kind != "claude" else journaling(
            AnswerJournal(cat, spec.kind), labeler.model, labeler.instructions.hash, budget_key, finished.append)
        labeler.label(routes, Budget(budget_left_usd), on_outcome=keep)
    except ClapError as exc:
        return _summarise(cat, finished, labeler.model, error=str(exc))
    finally:
        _close(labeler)
    return _summarise(cat, finished, labeler.model)


@task(task_run_name="label-{spec.kind}-batch")
def label_batch(catalog_root: str, spec: LabelerSpec, route_ids: tuple[str, ...], splits: tuple[str, ...],
                map_file: str | None, budget_usd: float | None, run_key: str | None = None,
                budget_key: str | None = None) -> ChunkResult:
    """A Message Batches run over ``route_ids``; ``run_key``: finish that earlier run (its batches are pending).
    ``budget_key``: the budget its batches are recorded under (their answers' label_usage.budget_key)."""
    from clap.labeling.batch_store import CatalogBatchStore

    cat = Catalog(catalog_root)
    routes = _routes(cat, splits, map_file, set(route_ids))
    labeler = make_labeler(spec)
    labeler.output_tokens = _measured_output_tokens(cat, spec.kind)  # what each reservation assumes
    store = CatalogBatchStore(cat, route_ids, budget_key)
    finished: list[LabelOutcome] = []
    try:
        labeler.label(routes, Budget(budget_usd), on_outcome=finished.append, store=store, run_key=run_key)
    except ClapError as exc:
        return _summarise(cat, finished, labeler.model, str(exc), tuple(store.read))
    finally:
        _close(labeler)
    return _summarise(cat, finished, labeler.model, batches_read=tuple(store.read))


@task(retries=2, retry_delay_seconds=2, retry_condition_fn=retry_on_io_error)
def pending_batch_runs(catalog_root: str) -> list:
    """clap.labeling.batch_store.PendingRun of every batch run an earlier run left unfinished, oldest first."""
    from clap.labeling.batch_store import CatalogBatchStore

    return CatalogBatchStore(Catalog(catalog_root)).pending_runs()


@task(retries=2, retry_delay_seconds=2, retry_condition_fn=retry_on_io_error)
def budget_spent(catalog_root: str, budget_key: str) -> float:
    return spent_under(Catalog(catalog_root), budget_key)


# Retried on I/O errors: a retry skips, table by table, the answers an earlier try wrote.
@task(retries=2, retry_delay_seconds=2, retry_condition_fn=retry_on_io_error)
def recover_answers(catalog_root: str, spec: LabelerSpec, splits: tuple[str, ...],
                    map_file: str | None) -> Recovered:
    """Commit what an earlier sync run journaled and never committed, then discard the entries."""
    cat = Catalog(catalog_root)
    return commit_journal(cat, spec.kind, lambda ids: _routes(cat, splits, map_file, ids), _code())


@task(retries=2, retry_delay_seconds=2, retry_condition_fn=retry_on_io_error)
def mark_batches_collected(catalog_root: str, batches_read: tuple[tuple[str, str], ...]) -> None:
    from clap.labeling.batch_store import CatalogBatchStore

    CatalogBatchStore(Catalog(catalog_root)).mark_collected(batches_read)


# Retried on I/O errors: every table's append is idempotent by the staged shard's digest, so a retry after a
# partial commit writes only what is missing.
@task(retries=2, retry_delay_seconds=2, retry_condition_fn=retry_on_io_error)
def commit_labels(catalog_root: str, spec: LabelerSpec, result: ChunkResult | None, splits: tuple[str, ...],
                  map_file: str | None, plan: LabelingPlan, triaged: tuple[str, ...] = (),
                  restored: tuple[tuple[str, str, int], ...] = (), budget_key: str | None = None) -> dict[str, int]:
    cat = Catalog(catalog_root)
    outcomes = read_staged(cat, result.staged) if result is not None and result.staged is not None else []
    ids = {o.route_id for o in outcomes} | set(triaged) | {r for r, _, _ in restored}
    routes = _routes(cat, splits, map_file, ids) if ids else []
    by_id = {r.route_id: r for r in routes}
    # a retried commit of answers skips what it wrote; a state-only commit (triage, restored) appends rows a retry
    # may append again, which say the same thing
    commit_key = result.staged.digest if result is not None and result.staged is not None else ""
    versions = commit_outcomes(cat, routes, outcomes, [by_id[i] for i in triaged], spec.kind, plan.model,
                               plan.instructions_hash, _code(), keys=plan.plan.keys, triage=plan.triage,
                               restored=[(by_id[r], outcome, n) for r, outcome, n in restored],
                               commit_key=commit_key, budget_key=budget_key,
                               staged=(result.staged.path,) if commit_key else ())
    journaled = [o.answer_id for o in outcomes if o.answer_id]
    if journaled:  # committed: the journal's copies are no longer needed
        AnswerJournal(cat, spec.kind).discard(journaled)
    return versions
