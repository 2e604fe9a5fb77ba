"""Where a refresh's tasks run: each stage's own task runner (threads, and worker processes for compute), or an
existing Dask cluster through prefect-dask, or a Ray cluster through prefect-ray, with the stages that need a GPU
held to the workers that declare one."""

from __future__ import annotations

import contextlib

from clap.refresh.config import Runner


def on_runner(stage_flow, runner: Runner):
    """``stage_flow`` with its tasks submitted to ``runner``'s cluster (the flow itself as it is for local)."""
    if runner.kind == "local":
        return stage_flow
    if runner.kind == "ray":
        from prefect_ray import RayTaskRunner

        return stage_flow.with_options(task_runner=RayTaskRunner(address=runner.address))
    from prefect_dask import DaskTaskRunner

    return stage_flow.with_options(task_runner=DaskTaskRunner(address=runner.address))


@contextlib.contextmanager
def stage_resources(runner: Runner, stage: str):
    """Inside, every task submitted asks the scheduler for a worker with ``runner.resource`` when ``stage`` is one
    of ``runner.gpu_stages`` (Dask annotations, or Ray's remote options: a worker without the resource never gets
    the task)."""
    if runner.kind == "local" or stage not in runner.gpu_stages:
        yield
        return
    if runner.kind == "ray":
        from prefect_ray.context import remote_options

        # Ray counts GPUs apart from custom resources
        wanted = {"num_gpus": 1} if runner.resource == "GPU" else {"resources": {runner.resource: 1}}
        with remote_options(**wanted):
            yield
        return
    import dask

    with dask.annotate(resources={runner.resource: 1}):
        yield
