"""Labeling flow: finish batch runs an earlier run left pending -> plan (cache, triage) -> one task per route
chunk (send, stage) -> one commit per chunk.

Chunks run one after another (each labels its routes concurrently, bounded by the labeler's settings), so the
budget is checked between chunks as well as inside them, and every chunk's answers are committed before the next
is sent: a run that dies loses at most the chunk in flight. A batch run's batches are marked collected only after
their answers are committed, so a run that dies in between reads them again instead of paying for new ones.
"""

from __future__ import annotations

from dataclasses import dataclass

from prefect import flow

from clap.errors import ClapError
from clap.labeling.factory import LabelerSpec
from clap.progress import progress
from tasks.labeling import (ChunkResult, LabelingPlan, commit_labels, label_batch, label_chunk,
                            mark_batches_collected, pending_batch_runs, plan_labeling)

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


def _batch(catalog_root, spec, ids, splits, map_file, budget, plan, commits, run_key=None) -> ChunkResult:
    result = label_batch(catalog_root, spec, ids, splits, map_file, budget, run_key)
    commits.append(commit_labels(catalog_root, spec, result, splits, map_file, plan))
    mark_batches_collected(catalog_root, result.batches_read)
    return result


def _stop_on_error(result: ChunkResult) -> None:
    if result.error is not None:
        raise ClapError(f"labeling stopped: {result.error} (the answers that came back are committed; rerun to go "
                        "on)")


@flow(name="label", validate_parameters=False)
def label_flow(catalog_root: str, spec: LabelerSpec, backbone_hash: str,
               splits: tuple[str, ...] = ("trainval", "test"), map_file: str | None = None,
               budget_usd: float | None = None, chunk_routes: int = CHUNK_ROUTES,
               show_progress: bool | None = None) -> LabelRun:
    commits: list[dict[str, int]] = []
    results: list[ChunkResult] = []
    resumed = 0
    if spec.kind == "claude" and spec.settings.mode == "batch":
        for run_key, route_ids, batch_ids in pending_batch_runs(catalog_root):
            # the plan below leaves out what this commits: only the routes still unanswered are finished here
            plan = plan_labeling(catalog_root, spec, splits, backbone_hash, map_file)
            left = tuple(r for r in route_ids if r in set(plan.plan.send))
            if left:
                result = _batch(catalog_root, spec, left, splits, map_file, budget_usd, plan, commits, run_key)
                results.append(result)
                resumed += result.sent
                _stop_on_error(result)
            else:  # every route it held was committed before the run died: nothing left to read
                mark_batches_collected(catalog_root, tuple((run_key, b) for b in batch_ids))
    plan = plan_labeling(catalog_root, spec, splits, backbone_hash, map_file)
    send = plan.plan.send
    if plan.plan.newly_triaged or plan.plan.restored:  # state only, no answers
        commits.append(commit_labels(catalog_root, spec, None, splits, map_file, plan, plan.plan.newly_triaged,
                                     plan.plan.restored))
    spent = sum(r.dollars for r in results)
    if send and spec.kind == "claude" and spec.settings.mode == "batch":
        left = None if budget_usd is None else max(0.0, budget_usd - spent)
        result = _batch(catalog_root, spec, send, splits, map_file, left, plan, commits)
        results.append(result)
        _stop_on_error(result)
    elif send:
        chunks = [send[i:i + chunk_routes] for i in range(0, len(send), chunk_routes)]
        with progress(f"labeling ({spec.kind})", len(send), show_progress) as advance:
            for k, ids in enumerate(chunks):
                left = None if budget_usd is None else max(0.0, budget_usd - spent)
                result = label_chunk(catalog_root, spec, ids, splits, map_file, left, k)
                results.append(result)
                spent += result.dollars
                commits.append(commit_labels(catalog_root, spec, result, splits, map_file, plan))
                advance(len(ids))
                _stop_on_error(result)
                if result.budget_stopped:
                    results.append(ChunkResult(None, 0.0, 0, sum(len(c) for c in chunks[k + 1:]), 0, 0))
                    break
    return LabelRun(plan, sum(r.sent for r in results) - resumed, sum(r.dollars for r in results),
                    sum(r.budget_stopped for r in results), sum(r.failed for r in results),
                    sum(r.flagged for r in results), resumed, tuple(commits))
