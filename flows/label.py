"""Labeling flow: commit what an earlier sync run journaled -> finish batch runs an earlier run left pending ->
plan (cache, triage) -> one task per route chunk (send, journal, stage) -> one commit per chunk.

Chunks run one after another (each labels its routes concurrently, bounded by the labeler's settings), so the
budget is checked between chunks as well as inside them, and every chunk's answers are committed before the next
is sent; each answer is journaled the moment it arrives, so a run that dies loses at most the requests in flight.
A batch run's batches are marked collected only after their answers are committed, so a run that dies in between
reads them again instead of paying for new ones.

``budget_key`` makes the budget one across runs: what every run under that key spent (label_usage) counts against
it. A refresh passes ``refresh:<its first run's id>``, which ``clap rerun`` carries to every rerun as a
``budget-of-<id>`` tag, so a rerun never gets a fresh budget.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from prefect import flow

from clap.errors import ClapError
from clap.labeling.labelers import LabelerSpec
from clap.labeling.journal import Recovered
from clap.progress import progress
from orchestration.catalog_lease import holds_catalog
from tasks.labeling import (ChunkResult, LabelingPlan, budget_spent, commit_labels, label_batch, label_chunk,
                            mark_batches_collected, pending_batch_runs, plan_labeling, recover_answers)

# the tag `clap rerun` gives a rerun of a refresh: the first run's id, whose labeling budget every rerun shares
BUDGET_TAG = "budget-of-"


def first_run_id(run_id: str, tags: Iterable[str]) -> str:
    """The run whose budget a run with these tags spends: the one its ``budget-of-`` tag names, else itself."""
    return next((t[len(BUDGET_TAG):] for t in tags if t.startswith(BUDGET_TAG)), run_id)


def refresh_budget_key() -> str:
    """The labeling budget key of the refresh run this is called in (clap.labeling: label_usage.budget_key)."""
    from prefect.runtime import flow_run

    if not flow_run.id:
        raise ClapError("refresh_budget_key needs a running flow")
    return f"refresh:{first_run_id(flow_run.id, flow_run.tags)}"


CHUNK_ROUTES = 64


@dataclass(frozen=True, slots=True)
class LabelRun:
    plan: LabelingPlan
    sent: int
    dollars: float
    budget_stopped: int  # routes left unsent by the budget
    failed: int  # transient failures: the next run sends them
    flagged: int  # invalid twice, unreadable, or refused: label_issues says why
    resumed: int  # routes answered by batches an earlier run had left pending
    commits: tuple[dict[str, int], ...]
    recovered: int = 0  # answers an earlier run journaled and never committed, committed by this one
    spent_before: float = 0.0  # dollars earlier runs spent under the same budget key


def _batch(catalog_root, spec, ids, splits, map_file, budget, plan, commits, run_key=None,
           budget_key=None) -> ChunkResult:
    result = label_batch(catalog_root, spec, ids, splits, map_file, budget, run_key, budget_key)
    commits.append(commit_labels(catalog_root, spec, result, splits, map_file, plan, budget_key=budget_key))
    mark_batches_collected(catalog_root, result.batches_read)
    return result


def _stop_on_error(result: ChunkResult) -> None:
    if result.error is not None:
        raise ClapError(f"labeling stopped: {result.error} (the answers that came back are committed; rerun to go "
                        "on)")


def _left(budget_usd: float | None, spent: float) -> float | None:
    return None if budget_usd is None else max(0.0, budget_usd - spent)


@flow(name="label-plan", validate_parameters=False)
def label_plan_flow(catalog_root: str, spec: LabelerSpec, backbone_hash: str,
                    splits: tuple[str, ...] = ("trainval", "test"), map_file: str | None = None) -> LabelingPlan:
    """What a labeling run would send, skip and read from the cache, and what it would cost; sends nothing and
    writes nothing (`clap label --dry-run`)."""
    return plan_labeling(catalog_root, spec, splits, backbone_hash, map_file)


@flow(name="label", validate_parameters=False)
@holds_catalog()
def label_flow(catalog_root: str, spec: LabelerSpec, backbone_hash: str,
               splits: tuple[str, ...] = ("trainval", "test"), map_file: str | None = None,
               budget_usd: float | None = None, chunk_routes: int = CHUNK_ROUTES,
               show_progress: bool | None = None, budget_key: str | None = None) -> LabelRun:
    commits: list[dict[str, int]] = []
    results: list[ChunkResult] = []
    resumed = 0
    recovered = recover_answers(catalog_root, spec, splits, map_file) if spec.kind == "claude" \
        else Recovered(0, 0.0, 0)
    # read after the recovery, which commits an earlier run's answers under their own budget keys
    before = budget_spent(catalog_root, budget_key) if budget_key is not None and budget_usd is not None else 0.0
    spent = before
    if spec.kind == "claude" and spec.settings.mode == "batch":
        for pending in pending_batch_runs(catalog_root):
            # the plan below leaves out what this commits: only the routes still unanswered are finished here
            plan = plan_labeling(catalog_root, spec, splits, backbone_hash, map_file)
            left = tuple(r for r in pending.route_ids if r in set(plan.plan.send))
            if left or pending.open_intents:
                # another budget's run is only collected: what it would send anew (re-asks, resubmissions) this
                # run's own plan sends under this budget
                mine = pending.budget_key == budget_key
                result = _batch(catalog_root, spec, left, splits, map_file, _left(budget_usd, spent) if mine else 0.0,
                                plan, commits, pending.run_key, pending.budget_key)
                results.append(result)
                resumed += result.sent
                spent += result.dollars if mine else 0.0
                _stop_on_error(result)
            else:  # every route it held was committed before the run died: nothing left to read
                mark_batches_collected(catalog_root, tuple((pending.run_key, b) for b in pending.batch_ids))
    plan = plan_labeling(catalog_root, spec, splits, backbone_hash, map_file)
    send = plan.plan.send
    if plan.plan.newly_triaged or plan.plan.restored:  # state only, no answers
        commits.append(commit_labels(catalog_root, spec, None, splits, map_file, plan, plan.plan.newly_triaged,
                                     plan.plan.restored))
    if send and spec.kind == "claude" and spec.settings.mode == "batch":
        result = _batch(catalog_root, spec, send, splits, map_file, _left(budget_usd, spent), plan, commits,
                        budget_key=budget_key)
        results.append(result)
        _stop_on_error(result)
    elif send:
        chunks = [send[i:i + chunk_routes] for i in range(0, len(send), chunk_routes)]
        with progress(f"labeling ({spec.kind})", len(send), show_progress) as advance:
            for k, ids in enumerate(chunks):
                result = label_chunk(catalog_root, spec, ids, splits, map_file, _left(budget_usd, spent), k,
                                     budget_key)
                results.append(result)
                spent += result.dollars
                commits.append(commit_labels(catalog_root, spec, result, splits, map_file, plan,
                                             budget_key=budget_key))
                advance(len(ids))
                _stop_on_error(result)
                if result.budget_stopped:
                    results.append(ChunkResult(None, 0.0, 0, sum(len(c) for c in chunks[k + 1:]), 0, 0))
                    break
    return LabelRun(plan, sum(r.sent for r in results) - resumed, sum(r.dollars for r in results),
                    sum(r.budget_stopped for r in results), sum(r.failed for r in results),
                    sum(r.flagged for r in results), resumed, tuple(commits), recovered.answers, before)
