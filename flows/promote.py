"""Promotion and rollback of the prompt pairs each roadblock's vehicles use (clap/promote/)."""

from __future__ import annotations

from dataclasses import dataclass

from prefect import flow

from clap.partition.frames import EvalProtocol
from clap.planner.artifacts import PlannerRef
from clap.promote.registry import Decision
from clap.promote.rule import PromotionRule
from orchestration.catalog_lease import holds_catalog
from tasks.promote import decide_promotions, decide_rollback, record_decisions


@dataclass(frozen=True, slots=True)
class PromotionRun:
    decisions: list[Decision]
    version: int | None  # the prompt_registry version holding them (None: nothing recorded)


@flow(name="promote", validate_parameters=False)
@holds_catalog()
def promote_flow(catalog_root: str, planner: PlannerRef, method: str, seed: int = 0, protocol: EvalProtocol = "test",
                 source: str = "oracle", rule: PromotionRule = PromotionRule(),
                 roadblocks: tuple[str, ...] | None = None, dry_run: bool = False) -> PromotionRun:
    plan = decide_promotions(catalog_root, planner, method, seed, protocol, source, rule, roadblocks)
    return PromotionRun(plan.decisions, None if dry_run else record_decisions(catalog_root, plan))


@flow(name="rollback", validate_parameters=False)
@holds_catalog()
def rollback_flow(catalog_root: str, backbone_hash: str, roadblock_id: str) -> PromotionRun:
    plan = decide_rollback(catalog_root, backbone_hash, roadblock_id)
    return PromotionRun(plan.decisions, record_decisions(catalog_root, plan))
