"""``clap runs``: recent flow runs from the Prefect API the commands use, with the tasks that failed in them."""

from __future__ import annotations

import json
import re
from typing import Optional

import typer
from rich.table import Table
from clap_cli.console import cli_errors, out, quiet_prefect


STATES = ("completed", "failed", "crashed", "cancelled", "running", "pending", "scheduled", "paused", "cancelling")


def run_rows(limit: int = 20, state: str | None = None, include_subflows: bool = False) -> list[dict]:
    """The newest flow runs (top-level ones unless ``include_subflows``), newest first, each with its failed task
    runs and failed subflow runs by name."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import (FlowRunFilter, FlowRunFilterParentTaskRunId, FlowRunFilterStateType,
                                                TaskRunFilter, TaskRunFilterState, TaskRunFilterStateType)
    from prefect.client.schemas.sorting import FlowRunSort

    bad = ["FAILED", "CRASHED"]
    # a served schedule's upcoming runs have no start time and would head the list: shown when asked for by state
    wanted = (FlowRunFilterStateType(not_any_=["SCHEDULED"]) if state is None
              else FlowRunFilterStateType(any_=[state.upper()]))
    flt = FlowRunFilter(
        parent_task_run_id=None if include_subflows else FlowRunFilterParentTaskRunId(is_null_=True),
        state={"type": wanted})
    out = []
    with get_client(sync_client=True) as client:
        runs = client.read_flow_runs(flow_run_filter=flt, sort=FlowRunSort.START_TIME_DESC, limit=limit)
        names = {}
        for run in runs:
            if run.flow_id not in names:
                names[run.flow_id] = client.read_flow(run.flow_id).name
            failed: list[str] = []
            if run.state is not None and run.state.type.value in bad:
                tasks = client.read_task_runs(
                    flow_run_filter=FlowRunFilter(id={"any_": [run.id]}),
                    task_run_filter=TaskRunFilter(state=TaskRunFilterState(type=TaskRunFilterStateType(any_=bad))))
                # a task run is named after its task plus a short run key ("label_routes-46a"): the task is the news
                failed += sorted({re.sub(r"-[0-9a-f]{3}$", "", t.name) for t in tasks})
                children = client.read_flow_runs(flow_run_filter=FlowRunFilter(
                    parent_flow_run_id={"any_": [run.id]}, state={"type": FlowRunFilterStateType(any_=bad)}))
                failed += sorted(f"subflow {c.name}" for c in children)
            seconds = run.total_run_time.total_seconds() if run.total_run_time is not None else None
            if not seconds and run.start_time and run.end_time:  # the server sums time in Running states only
                seconds = (run.end_time - run.start_time).total_seconds()
            out.append({"id": str(run.id), "flow": names[run.flow_id], "name": run.name,
                        "state": run.state.name if run.state else "-",
                        "start": run.start_time.isoformat(timespec="seconds") if run.start_time else None,
                        "seconds": seconds, "failed": failed,
                        "message": next(iter((run.state.message or "").splitlines()), "")[:300] if run.state else ""})
    return out


app = typer.Typer()


@app.command("runs")
@cli_errors
def runs(state: Optional[str] = typer.Option(None, "--state", help=f"Only runs in this state ({', '.join(STATES)})."),
         limit: int = typer.Option(20, "--limit", help="How many runs, newest first."),
         include_subflows: bool = typer.Option(False, "--subflows", help="List subflow runs too."),
         as_json: bool = typer.Option(False, "--json", help="Print JSON.")) -> None:
    """Recent flow runs with their state, duration and the tasks that failed in them."""
    from clap.errors import ClapError

    if state is not None and state.lower() not in STATES:
        raise ClapError(f"--state {state!r}: expected one of {', '.join(STATES)}")
    if limit < 1:
        raise ClapError("--limit must be at least 1")
    quiet_prefect()
    rows = run_rows(limit, state, include_subflows)
    if as_json:
        print(json.dumps(rows, indent=1))
        return
    if not rows:
        out.print("no flow runs" + (f" in state {state}" if state else ""))
        return
    table = Table(title="flow runs, newest first")
    for col in ("started", "flow", "run", "state", "seconds", "failed tasks", "message", "id"):
        table.add_column(col, overflow="fold")
    for r in rows:
        table.add_row(r["start"] or "-", r["flow"], r["name"], r["state"],
                      "-" if r["seconds"] is None else f"{r['seconds']:.1f}", ", ".join(r["failed"]) or "-",
                      r["message"], r["id"])
    out.print(table)
