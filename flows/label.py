"""Labeling flow: plan (cache, triage) -> one task per route chunk (send, stage) -> one commit per chunk.

Chunks run one after another (each labels its routes concurrently, bounded by the labeler's settings), so the
budget is checked between chunks as well as inside them, and every chunk's answers are committed before the next
is sent: a run that dies loses at most the chunk in flight.
"""

from __future__ import annotations

from dataclasses import dataclass

from prefect import flow

from clap.labeling.factory import LabelerSpec
from clap.progress import progress
from tasks.labeling import ChunkResult, LabelingPlan, commit_labels, label_batch, label_chunk, plan_labeling

CHUNK_ROUTES = 64


@dataclass(frozen=True, slots=True)
class LabelRun:
    plan: LabelingPlan
    sent: int
    dollars: float
    budget_stopped: int  # routes left unsent by the budget
    failed: int  # transient failures: the next run sends them
    flagged: int  # invalid twice, or refused: label_issues says why
    commits: tuple[dict[str, int], ...]


@flow(name="label", validate_parameters=False)
def label_flow(catalog_root: str, spec: LabelerSpec, backbone_hash: str,
               splits: tuple[str, ...] = ("trainval", "test"), map_file: str | None = None,
               budget_usd: float | None = None, chunk_routes: int = CHUNK_ROUTES,
               show_progress: bool | None = None) -> LabelRun:
    plan = plan_labeling(catalog_root, spec, splits, backbone_hash, map_file)
    send = plan.plan.send
    results: list[ChunkResult] = []
    commits = []
    # the triaged routes' state is committed first, with no answers
    if plan.plan.newly_triaged:
        commits.append(commit_labels(catalog_root, spec, None, plan.plan.newly_triaged, splits, map_file, plan))
    spent = 0.0
    if send and spec.settings.mode == "batch" and spec.kind == "claude":
        result = label_batch(catalog_root, spec, send, splits, map_file, budget_usd)
        results.append(result)
        commits.append(commit_labels(catalog_root, spec, result, (), splits, map_file, plan))
    elif send:
        chunks = [send[i:i + chunk_routes] for i in range(0, len(send), chunk_routes)]
        with progress(f"labeling ({spec.kind})", len(send), show_progress) as advance:
            for k, ids in enumerate(chunks):
                left = None if budget_usd is None else max(0.0, budget_usd - spent)
                result = label_chunk(catalog_root, spec, ids, splits, map_file, left, k)
                results.append(result)
                spent += result.dollars
                commits.append(commit_labels(catalog_root, spec, result, (), splits, map_file, plan))
                advance(len(ids))
                if result.budget_stopped:
                    results.append(ChunkResult(result.staged, 0.0, 0, sum(len(c) for c in chunks[k + 1:]), 0, 0))
                    break
    return LabelRun(plan, sum(r.sent for r in results), sum(r.dollars for r in results),
                    sum(r.budget_stopped for r in results), sum(r.failed for r in results),
                    sum(r.flagged for r in results), tuple(commits))
