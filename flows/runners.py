"""Where a refresh's tasks run: each stage's own task runner (threads, and worker processes for compute), or an
existing Dask cluster through prefect-dask, with the stages that need a GPU held to the workers that declare one."""

from __future__ import annotations

import contextlib

from clap.refresh.config import Runner


def on_runner(stage_flow, runner: Runner):
    """``stage_flow`` with its tasks submitted to ``runner``'s cluster (the flow itself as it is for local)."""
    if runner.kind == "local":
        return stage_flow
    from prefect_dask import DaskTaskRunner

    return stage_flow.with_options(task_runner=DaskTaskRunner(address=runner.address))


@contextlib.contextmanager
def stage_resources(runner: Runner, stage: str):
    """Inside, every task submitted asks the scheduler for a worker with ``runner.resource`` when ``stage`` is one
    of ``runner.gpu_stages`` (Dask annotations: a worker without the resource never gets the task)."""
    if runner.kind != "dask" or stage not in runner.gpu_stages:
        yield
        return
    import dask

    with dask.annotate(resources={runner.resource: 1}):
        yield
