"""Prefect tasks of the refresh itself: each finished stage's summary and the report's link, as artifacts on the
run (the UI's Artifacts tab; `prefect artifact ls`)."""

from __future__ import annotations

from pathlib import Path

from prefect import task
from prefect.artifacts import create_link_artifact, create_table_artifact

from clap.refresh.config import RefreshConfig, load
from clap.refresh.summary import StageSummary
from clap.refresh.template import TemplateOptions, write_world_config
from tasks.policy import retry_on_io_error


# Not retried: an artifact is a note on the run; the flow takes its state, so a lost one does not fail the refresh
# that did the work.
@task(task_run_name="publish-{summary.stage}")
def publish_stage(summary: StageSummary) -> None:
    # keyed by stage, so the UI shows each stage's history across refreshes
    create_table_artifact([summary.row()], key=f"refresh-{summary.stage}",
                          description=f"refresh stage {summary.stage}: {summary.note}")


@task
def publish_report_link(markdown: str) -> None:
    create_link_artifact(Path(markdown).resolve().as_uri(), link_text="evaluation report", key="refresh-report-link",
                         description="the refresh's evaluation report (Markdown, with its figures beside it)")


# Not cached: writing a file of a few lines is cheaper than looking it up, and the file is what the user edits
@task(retry_condition_fn=retry_on_io_error, retries=2, retry_delay_seconds=2)
def write_refresh_config(world: str, out: str, options: TemplateOptions) -> str:
    return str(write_world_config(world, out, options))


@task
def load_refresh_config(path: str) -> RefreshConfig:
    return load(path)
