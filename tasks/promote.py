"""Prefect tasks of promotion: decide for every roadblock of a trained run, then record the decisions in one commit.

Neither is cached: a decision depends on what is current, which every promotion and rollback changes."""

from __future__ import annotations

from datetime import datetime, timezone

from prefect import task

from clap.catalog import Catalog
from clap.partition.frames import EvalProtocol
from clap.planner.artifacts import PlannerRef
from clap.promote.decisions import Plan, promotions, rollback
from clap.promote.registry import record
from clap.promote.rule import PromotionRule
from clap.promote.score import HeldOutScorer
from clap.version import code_version
from tasks.policy import retry_on_io_error


def _code() -> str:
    return code_version(__name__)


@task(retry_condition_fn=retry_on_io_error, retries=2, retry_delay_seconds=2)
def decide_promotions(catalog_root: str, planner: PlannerRef, method: str, seed: int, protocol: EvalProtocol,
                      source: str, rule: PromotionRule, roadblocks: tuple[str, ...] | None) -> Plan:
    catalog = Catalog(catalog_root)
    validation = catalog.version("validation_split") if protocol == "validation" else None
    scorer = HeldOutScorer(catalog, planner, protocol, source, validation)
    return promotions(catalog, planner.backbone_hash, method, seed, protocol, scorer, rule, source,
                      list(roadblocks) if roadblocks else None)


@task
def decide_rollback(catalog_root: str, backbone_hash: str, roadblock_id: str) -> Plan:
    return rollback(Catalog(catalog_root), backbone_hash, roadblock_id)


@task(retry_condition_fn=retry_on_io_error, retries=2, retry_delay_seconds=2)
def record_decisions(catalog_root: str, plan: Plan) -> int | None:
    # one commit for the whole run: a run that fails before it changes nothing that is current; a retry after a
    # commit whose answer was lost finds its own commit and writes nothing again
    return record(Catalog(catalog_root), plan.decisions, datetime.now(timezone.utc).isoformat(timespec="seconds"),
                  _code(), plan.seen_version)
