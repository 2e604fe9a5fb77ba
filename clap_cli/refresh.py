"""``clap refresh``, ``clap refresh init``, ``clap rerun`` and ``clap serve``: the whole pipeline as one run, once, again
after a failure, or on a schedule."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table
from clap_cli.console import cli_errors, out, quiet_prefect


def print_stages(out, summaries) -> None:
    from clap.refresh.summary import COLUMNS

    table = Table(title="refresh stages")
    for col in COLUMNS:
        table.add_column(col.replace("_", " "), overflow="fold")
    for s in summaries:
        row = s.row()
        table.add_row(*(str(row[c]) for c in COLUMNS))
    out.print(table)


def _run(out, config, run_name: str | None = None, tags: tuple[str, ...] = ()) -> str:
    """Run the refresh in this process on ``config`` (the record `load` made, or a stored run's mapping); its flow
    run id. A failed run raises one line naming the stage and the command that reruns it."""
    from prefect import tags as prefect_tags

    from clap.errors import ClapError
    from flows.refresh import refresh_flow

    flow = refresh_flow.with_options(flow_run_name=run_name) if run_name else refresh_flow
    with prefect_tags("clap", "refresh", *tags):
        state = flow(config, return_state=True)
    run_id = str(state.state_details.flow_run_id)
    if not state.is_completed():
        exc = state.result(raise_on_failure=False)
        reason = " ".join(str(exc).split()) if isinstance(exc, BaseException) else (state.message or state.name)
        raise ClapError(f"{reason} (run {run_id}; after the cause is fixed, `clap rerun {run_id}` redoes only what "
                        "failed and what follows it)")
    run = state.result()
    print_stages(out, run.stages)
    if run.promoted:
        out.print(f"promoted: {', '.join(run.promoted)}")
    if run.report:
        out.print(f"report: {run.report}")
    out.print(f"run {run_id}")
    return run_id


def _print_tasks(out, run_id: str) -> None:
    from orchestration.task_runs import flow_run_tasks, state_counts

    tasks = flow_run_tasks(run_id)
    counts = state_counts(tasks)
    by_flow: dict[str, dict[str, int]] = {}
    for t in tasks:
        by_flow.setdefault(t.flow, {}).setdefault(t.state, 0)
        by_flow[t.flow][t.state] += 1
    out.print("task runs: " + ", ".join(f"{n} {s.lower()}" for s, n in sorted(counts.items())) + "; by flow: "
              + "; ".join(f"{f} " + ", ".join(f"{n} {s.lower()}" for s, n in sorted(c.items()))
                          for f, c in by_flow.items()))


app = typer.Typer()

refresh_app = typer.Typer(help="Every stage as one run: ingest, planner, label, partition, augment, train, "
                               "promote, report.", invoke_without_command=True)
app.add_typer(refresh_app, name="refresh")


@refresh_app.callback()
@cli_errors
def refresh(ctx: typer.Context,
            config: Optional[Path] = typer.Option(None, "--config", help="A refresh.yaml (`clap refresh init` "
                                                  "writes one)."),
            runner: Optional[str] = typer.Option(None, "--runner", help="local, dask or ray (with --address): "
                                                 "overrides the config's runner.kind."),
            address: Optional[str] = typer.Option(None, "--address", help="The cluster: a Dask scheduler, "
                                                  "tcp://HOST:PORT; a Ray cluster, auto or ray://HOST:10001."
                                                  )) -> None:
    """Run the refresh once, as its config says."""
    if ctx.invoked_subcommand is not None:
        return
    import dataclasses

    from clap.errors import ClapError
    from clap.refresh.config import check, load

    if config is None:
        raise ClapError("clap refresh needs --config FILE (`clap refresh init --world DIR --out FILE` writes one)")
    cfg = load(config)
    if runner is not None or address is not None:
        if runner not in (None, "local", "dask", "ray"):
            raise ClapError(f"--runner {runner!r}: expected local, dask or ray")
        if runner is not None:
            kind = runner
        else:  # an address alone keeps the config's cluster kind, or means Dask's
            kind = cfg.runner.kind if cfg.runner.kind != "local" else "dask"
        # the config's address holds for its own kind of cluster only; its GPU stages for either
        same = kind == cfg.runner.kind
        if kind == "local":
            chosen = dataclasses.replace(cfg.runner, kind=kind, address=None, gpu_stages=())
        else:
            chosen = dataclasses.replace(cfg.runner, kind=kind,
                                         address=address or (cfg.runner.address if same else None))
        try:
            cfg = check(dataclasses.replace(cfg, runner=chosen))
        except ClapError as exc:
            raise ClapError(f"--runner/--address: {exc}") from None
    name = {"dask": "Dask", "ray": "Ray"}.get(cfg.runner.kind)
    where = f"; tasks on the {name} cluster at {cfg.runner.address}" if name else ""
    if "://" not in str(cfg.catalog):
        from clap.catalog import Catalog
        from clap.lease import refuse_if_held

        # before a flow run exists, so a refusal is one line (the flow takes the lease itself, and refuses a
        # refresh that started in the same moment with Prefect's traceback in the log)
        refuse_if_held(Catalog(cfg.catalog), f"refresh {config}")
    out.print(f"refresh {config}: stages {', '.join(cfg.stages)}; catalog {cfg.catalog}{where}")
    quiet_prefect()
    run_id = _run(out, cfg)
    _print_tasks(out, run_id)


@refresh_app.command("init")
@cli_errors
def init(world: Path = typer.Option(..., "--world", help="A synthetic world (`clap world generate`)."),
         out_file: Path = typer.Option(..., "--out", help="The refresh.yaml to write (its catalog and report "
                                       "go beside it)."),
         methods: Optional[str] = typer.Option(None, "--methods", help="Comma-separated methods, or a list "
                                               "(default: demo)."),
         seeds: int = typer.Option(1, "--seeds"),
         quick: bool = typer.Option(False, "--quick", help="Smoke-test budgets: check the wiring, not the "
                                    "method."),
         force: bool = typer.Option(False, "--force", help="Overwrite an existing file.")) -> None:
    """Write a working refresh config for a synthetic world."""
    from clap.errors import ClapError
    from clap.refresh.template import write_world_config

    if out_file.exists() and not force:
        raise ClapError(f"{out_file} exists; pass --force to overwrite it")
    from clap.methods.registry import parse_methods

    chosen = parse_methods(methods) if methods else None
    path = write_world_config(world, out_file, methods=chosen, seeds=seeds, quick=quick)
    out.print(f"wrote {path}; run it with `clap refresh --config {path}`")


@app.command("rerun")
@cli_errors
def rerun(run_id: str = typer.Argument(..., help="A failed refresh's flow run id (`clap runs --state failed`)."),
          force: bool = typer.Option(False, "--force", help="Rerun a run that did not fail too.")) -> None:
    """Run a failed refresh again with its own parameters: what succeeded is read from the cache, only what
    failed and what follows it executes."""
    from uuid import UUID

    from clap.errors import ClapError

    try:
        UUID(run_id)
    except ValueError:
        raise ClapError(f"{run_id!r} is not a flow run id (`clap runs --state failed` lists them)") from None
    quiet_prefect()
    from prefect.client.orchestration import get_client
    from prefect.exceptions import ObjectNotFound

    with get_client(sync_client=True) as client:
        try:
            flow_run = client.read_flow_run(UUID(run_id))
        except ObjectNotFound:
            raise ClapError(f"no flow run {run_id} on this Prefect API") from None
        name = client.read_flow(flow_run.flow_id).name
    if name != "refresh":
        raise ClapError(f"run {run_id} is a {name} run; clap rerun reruns refresh runs (rerun a stage's own "
                        "command: its finished work comes from the cache)")
    state = flow_run.state.type.value if flow_run.state else "UNKNOWN"
    if state not in ("FAILED", "CRASHED", "CANCELLED") and not force:
        raise ClapError(f"run {run_id} is {flow_run.state.name if flow_run.state else state}, not failed; "
                        "pass --force to run it again anyway")
    from clap.refresh.config import parse_stored
    from clap.refresh.trust import refuse_trusted_pickle

    config = parse_stored(flow_run.parameters["config"])
    refuse_trusted_pickle(config, f"`clap rerun {run_id}`")
    out.print(f"rerunning {flow_run.name} ({run_id}, {flow_run.state.name if flow_run.state else state})")
    from flows.label import BUDGET_TAG, first_run_id

    # every rerun spends the first run's labeling budget: the tag names that run, however many reruns deep
    new_id = _run(out, config, f"{flow_run.name}-rerun",
                  (f"rerun-of-{run_id}", BUDGET_TAG + first_run_id(run_id, flow_run.tags or ())))
    _print_tasks(out, new_id)


@app.command("serve")
@cli_errors
def serve(config: Path = typer.Option(..., "--config", help="A refresh.yaml with a schedule.cron."),
          limit: Optional[int] = typer.Option(None, "--limit", help="Runs at once (default: Prefect's)."),
          pool: Optional[str] = typer.Option(None, "--pool", help="Create the deployment on this work pool "
                                             "instead (`prefect work-pool create NAME --type process`) and "
                                             "return: its workers run it (`prefect worker start --pool NAME`).")
          ) -> None:
    """Serve the refresh on its cron schedule through Prefect (until Ctrl-C); runs can also be triggered
    (`prefect deployment run refresh/NAME`). With --pool, a work pool's workers run it instead."""
    from clap.errors import ClapError
    from clap.refresh.config import as_parameters, load

    if pool is not None and limit is not None:
        raise ClapError("--limit is for the serving process; a work pool's runs at once are its own setting "
                        "(`prefect work-pool set-concurrency-limit`)")
    cfg = load(config)
    from clap.refresh.trust import refuse_trusted_pickle

    refuse_trusted_pickle(cfg, f"{config}, which `clap serve` would run as a deployment")
    quiet_prefect()
    from prefect.flows import EntrypointType
    from prefect.schedules import Cron

    from flows.refresh import refresh_flow

    schedules = [Cron(cfg.schedule.cron, timezone=cfg.schedule.timezone)] if cfg.schedule.cron else []
    when = f"on `{cfg.schedule.cron}` ({cfg.schedule.timezone})" if cfg.schedule.cron else "unscheduled"
    if pool is not None:
        # by module path, as served: a worker imports the installed package (`pip install -e .` of this
        # repository on its machine), never the file, whose folder holds a flows/train.py that would shadow clap
        deployment = refresh_flow.to_deployment(name=cfg.name, schedules=schedules,
                                                parameters={"config": as_parameters(cfg)},
                                                tags=["clap", "refresh"],
                                                description=f"the refresh of {config.resolve()}",
                                                entrypoint_type=EntrypointType.MODULE_PATH, work_pool_name=pool)
        deployment_id = deployment.apply(work_pool_name=pool)
        out.print(f"deployed refresh/{cfg.name} to work pool {pool} {when} (deployment {deployment_id}); "
                  f"stages {', '.join(cfg.stages)}; `prefect worker start --pool {pool}` runs it")
        return
    out.print(f"serving refresh/{cfg.name} {when}; stages {', '.join(cfg.stages)}; Ctrl-C stops")
    # the module path, not a file path: the runner's child process imports the installed package from anywhere
    refresh_flow.serve(name=cfg.name, schedules=schedules, parameters={"config": as_parameters(cfg)},
                       tags=["clap", "refresh"], description=f"the refresh of {config.resolve()}",
                       limit=limit, entrypoint_type=EntrypointType.MODULE_PATH, print_starting_message=False)
