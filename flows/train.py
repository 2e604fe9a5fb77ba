"""CLAP flow: partition -> validation split -> one cached job per roadblock x method x seed -> one commit."""

from __future__ import annotations

from dataclasses import dataclass

from prefect import flow
from prefect.futures import as_completed, wait
from prefect.task_runners import ThreadPoolTaskRunner

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.jobs.commit_runs import RunCommit
from clap.methods.registry import ALL_METHODS
from clap.methods.settings import ClapSettings
from clap.partition.frames import EvalProtocol
from clap.planner.artifacts import PlannerRef
from clap.progress import progress
from orchestration.catalog_lease import holds_catalog
from orchestration.recovery import results_whole
from tasks.train import build_partition, build_validation_split, commit, plan_run, train_and_evaluate


@dataclass(frozen=True, slots=True)
class ClapRun:
    partition_version: int
    validation_version: int
    commit: RunCommit
    job_states: dict[str, str]  # task run name -> final state ("Cached", "Completed")

    @property
    def trained(self) -> int:
        return sum(s != "Cached" for s in self.job_states.values())


# Each job's compute runs in a worker process (tasks/workers.py); two threads keep both workers busy.
@flow(name="clap", task_runner=ThreadPoolTaskRunner(max_workers=2), validate_parameters=False)
@holds_catalog()
def clap_flow(catalog_root: str, planner: PlannerRef, oracle: str | None, geofence: str,
              methods: tuple[str, ...] = ALL_METHODS, seeds: tuple[int, ...] = (0,),
              settings: ClapSettings = ClapSettings(), protocol: EvalProtocol = "test",
              show_progress: bool | None = None, labels: str = "oracle", eval_labels: str | None = None,
              label_partition_version: int | None = None,
              eval_views: tuple[str, ...] = ("clear",), drivable_area: str | None = None) -> ClapRun:
    """``labels``: the partition source prompts train on (a labeler's, built by the partition flow, whose
    version is ``label_partition_version``); ``eval_labels``: the source of the held-out labels (default the
    same). The oracle's partition is (re)built from the world's labels here; a labeler's only by its own flow.
    ``eval_views``: the pixels every job is evaluated in (clear, and for Table 3 the shifted views).
    ``drivable_area``: the map's GeoJSON of road surfaces, for the plans' drivable-area compliance and PDM-shaped
    score (None: collisions, progress, time to collision and comfort only)."""
    eval_labels = eval_labels or labels
    versions = [v for v in (build_partition(catalog_root, oracle) if oracle is not None else None,
                            label_partition_version) if v is not None]
    if not versions:
        raise ClapError("no partition to train from: give the world's oracle labels or a labeler's partition")
    # every source's rows live in one table: its newest version holds every source's newest rows
    partition_version = max(versions)
    validation_version = build_validation_split(catalog_root, partition_version, labels)
    plan = plan_run(catalog_root, planner, partition_version, geofence, methods, seeds, protocol, labels,
                    eval_labels, eval_views)
    futures = [train_and_evaluate.submit(catalog_root, planner, job, settings, partition_version,
                                         validation_version, plan.roadblocks, plan.notice,
                                         plan.job_inputs(job, settings), drivable_area) for job in plan.jobs]
    with progress(f"prompt jobs ({protocol} protocol)", len(futures), show_progress) as advance:
        for _ in as_completed(futures):
            advance()
    wait(futures)  # the final states (a Dask future's may lag behind as_completed)
    failed = [(j, f) for j, f in zip(plan.jobs, futures) if not f.state.is_completed()]
    if failed:
        names = ", ".join(f"{j.method}/{j.scope}/seed{j.seed}" for j, _ in failed[:5])
        raise RuntimeError(f"{len(failed)} of {len(futures)} prompt jobs failed ({names}); nothing committed. "
                           f"First failure: {failed[0][1].state.message}. After a transient error, rerun the same "
                           "command: finished jobs come from the cache.")
    cat = Catalog(catalog_root)
    results = results_whole(futures, lambda r: r.prompts is not None and not cat.has_file(r.prompts),
                            lambda i: train_and_evaluate.with_options(refresh_cache=True).submit(
                                catalog_root, planner, plan.jobs[i], settings, partition_version, validation_version,
                                plan.roadblocks, plan.notice, plan.job_inputs(plan.jobs[i], settings),
                                drivable_area))
    states = {f"{j.method}-{j.scope}-seed{j.seed}": f.state.name for j, f in zip(plan.jobs, futures)}
    return ClapRun(partition_version, validation_version,
                   commit(catalog_root, results, planner, partition_version), states)
