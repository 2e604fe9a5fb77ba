"""Prefect tasks of route labeling: plan (cache and triage), one task per route chunk that sends and stages the
answers, one commit per chunk, and the batch-API run."""

from __future__ import annotations

from dataclasses import dataclass

from prefect import task

from clap.catalog import Catalog, FileRef
from clap.labeling.base import Budget, LabelOutcome
from clap.labeling.factory import LabelerSpec, load_prompt, make_labeler
from clap.labeling.plan import CostEstimate, LabelPlan, estimate_cost, plan_labels
from clap.labeling.routes import RouteInput, read_route_inputs
from clap.labeling.store import commit_outcomes, current_requests, read_staged, stage_outcomes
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
    prompt_hash: str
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


@task(retries=2, retry_delay_seconds=2, retry_condition_fn=retry_on_io_error)
def plan_labeling(catalog_root: str, spec: LabelerSpec, splits: tuple[str, ...], backbone_hash: str,
                  map_file: str | None) -> LabelingPlan:
    # not cached: the plan reads the labeling tables' current state, which is what decides what to send
    cat = Catalog(catalog_root)
    routes = _routes(cat, splits, map_file)
    labeler = make_labeler(spec, client=None) if spec.kind == "kinematic" else None
    prompt = load_prompt(spec)
    keyer = labeler if labeler is not None else _ClaudeKeys(spec, prompt)
    plan = plan_labels(routes, keyer, frozen_ade(cat, backbone_hash, splits), spec.settings.triage_delta,
                       current_requests(cat, spec.kind))
    by_id = {r.route_id: r for r in routes}
    out_tokens = _measured_output_tokens(cat, spec.kind)

    def cost(ids) -> CostEstimate:
        return estimate_cost([by_id[i] for i in ids], prompt, spec.settings, out_tokens)

    model = labeler.model if labeler is not None else spec.settings.model
    return LabelingPlan(plan, model, prompt.hash, cost(plan.send), cost(plan.triaged), cost(plan.cached),
                        len(routes))


class _ClaudeKeys:
    """The Claude labeler's request keys without building a client (a dry run needs no API key)."""

    def __init__(self, spec: LabelerSpec, prompt) -> None:
        self.spec, self.prompt = spec, prompt

    def request_key(self, route: RouteInput) -> str:
        from clap.labeling.request import request_key

        return request_key(route, self.spec.settings, self.prompt)


@dataclass(frozen=True, slots=True)
class ChunkResult:
    staged: FileRef
    dollars: float
    sent: int
    budget_stopped: int  # routes left unsent because the budget was spent
    failed: int  # transient failures (sent again by the next run)
    flagged: int


def _summarise(catalog: Catalog, outcomes: list[LabelOutcome], model: str) -> ChunkResult:
    dollars = sum(u.dollars(model, o.batch) for o in outcomes for u in o.usage)
    return ChunkResult(stage_outcomes(catalog, outcomes), dollars,
                       sum(o.issue_kind != "budget" for o in outcomes),
                       sum(o.issue_kind == "budget" for o in outcomes),
                       sum(o.transient and o.issue_kind != "budget" for o in outcomes),
                       sum(o.issue is not None and not o.transient for o in outcomes))


# No Prefect retries and no result cache: a chunk's requests are paid for, the SDK already retried what is
# transient, and the label_requests table (committed after every chunk) is what keeps a rerun from paying twice.
@task(task_run_name="label-{spec.kind}-chunk{index}")
def label_chunk(catalog_root: str, spec: LabelerSpec, route_ids: tuple[str, ...], splits: tuple[str, ...],
                map_file: str | None, budget_left_usd: float | None, index: int) -> ChunkResult:
    cat = Catalog(catalog_root)
    routes = _routes(cat, splits, map_file, set(route_ids))
    labeler = make_labeler(spec)
    try:
        outcomes = labeler.label(routes, Budget(budget_left_usd))
    finally:
        _close(labeler)
    return _summarise(cat, outcomes, labeler.model)


def _close(labeler) -> None:
    """Close the SDK client a labeler built, so its pooled sockets do not outlive the task."""
    client = getattr(labeler, "client", None)
    if client is not None:
        client.close()


@task(task_run_name="label-{spec.kind}-batch")
def label_batch(catalog_root: str, spec: LabelerSpec, route_ids: tuple[str, ...], splits: tuple[str, ...],
                map_file: str | None, budget_usd: float | None) -> ChunkResult:
    from clap.labeling.batch_store import CatalogBatchStore

    cat = Catalog(catalog_root)
    routes = _routes(cat, splits, map_file, set(route_ids))
    labeler = make_labeler(spec)
    try:
        outcomes = labeler.label(routes, Budget(budget_usd), store=CatalogBatchStore(cat))
    finally:
        _close(labeler)
    return _summarise(cat, outcomes, labeler.model)


@task(retries=2, retry_delay_seconds=2, retry_condition_fn=retry_on_io_error)
def commit_labels(catalog_root: str, spec: LabelerSpec, result: ChunkResult | None, triaged: tuple[str, ...],
                  splits: tuple[str, ...], map_file: str | None, plan: LabelingPlan) -> dict[str, int]:
    cat = Catalog(catalog_root)
    outcomes = read_staged(cat, result.staged) if result is not None else []
    ids = {o.route_id for o in outcomes} | set(triaged)
    routes = _routes(cat, splits, map_file, ids) if ids else []
    by_id = {r.route_id: r for r in routes}
    return commit_outcomes(cat, routes, outcomes, [by_id[i] for i in triaged], spec.kind, plan.model,
                           plan.prompt_hash, _code(), triage_keys=plan.plan.keys)
