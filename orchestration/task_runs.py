"""The task runs of one flow run and of every subflow under it, from the Prefect API: what a rerun executed and what
it read from the cache."""

from __future__ import annotations

import re
import time
from collections import Counter
from dataclasses import dataclass
from uuid import UUID

FINAL = {"COMPLETED", "FAILED", "CRASHED", "CANCELLED"}


@dataclass(frozen=True, slots=True)
class TaskRunState:
    name: str  # the task run's name: the task's own, or its task_run_name ("ingest-log-0001", "predict-trainval")
    flow: str  # the flow it ran in: the refresh, or a stage's flow (ingest, label, clap, ...)
    state: str  # Completed | Cached | Failed | ...


def _task_name(name: str) -> str:
    # an unnamed task run is its task's name plus a short run key ("commit-46a"): the task is the news
    return re.sub(r"-[0-9a-f]{3}$", "", name)


def flow_run_tasks(flow_run_id: str | UUID, settle_s: float = 60.0) -> list[TaskRunState]:
    """Every task run under ``flow_run_id`` (subflows' included, the task runs that stand for a subflow left
    out). Prefect 3 records task states through its event pipeline, after the flow run's own: this waits up to
    ``settle_s`` for every task run to reach a final state."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter

    deadline = time.monotonic() + settle_s
    with get_client(sync_client=True) as client:
        while True:
            runs, frontier = {}, [UUID(str(flow_run_id))]
            while frontier:
                for run in client.read_flow_runs(flow_run_filter=FlowRunFilter(id={"any_": frontier})):
                    runs[run.id] = run
                children = client.read_flow_runs(flow_run_filter=FlowRunFilter(
                    parent_flow_run_id={"any_": frontier}))
                frontier = [c.id for c in children if c.id not in runs]
            standing = {r.parent_task_run_id for r in runs.values() if r.parent_task_run_id is not None}
            tasks = client.read_task_runs(flow_run_filter=FlowRunFilter(id={"any_": list(runs)}))
            tasks = [t for t in tasks if t.id not in standing]
            settled = all(t.state is not None and t.state.type.value in FINAL for t in tasks)
            if settled or time.monotonic() > deadline:
                flows = {r.flow_id: client.read_flow(r.flow_id).name for r in runs.values()}
                return [TaskRunState(_task_name(t.name), flows[runs[t.flow_run_id].flow_id],
                                     t.state.name if t.state else "-") for t in tasks]
            time.sleep(1.0)


def state_counts(tasks: list[TaskRunState]) -> Counter:
    return Counter(t.state for t in tasks)
