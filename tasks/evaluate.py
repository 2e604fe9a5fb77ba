"""Prefect task: the evaluation report (Markdown + PNG) from the evaluation table."""

from __future__ import annotations

from prefect import task

from clap.catalog import Catalog
from clap.evaluate.report import EvaluationReport, write_evaluation_report
from tasks.policy import retry_on_io_error


# Not cached: it only reads the catalog, takes seconds, and its files live outside the catalog.
@task(retry_condition_fn=retry_on_io_error, retries=2, retry_delay_seconds=2)
def evaluation_report(catalog_root: str, out: str, split: str = "test", figure_method: str | None = None,
                      backbone_hash: str | None = None) -> EvaluationReport:
    return write_evaluation_report(Catalog(catalog_root), out, split, backbone_hash, figure_method)
