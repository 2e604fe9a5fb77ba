"""Prefect tasks of CLAP prompt training and evaluation: partition, validation split, one job per
roadblock x method x seed, the run's commit."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from prefect import task

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.evaluate.notice import NOTICE_FILE, notice_hints, words_for_roadblocks
from clap.hashing import file_digest, stable_hash
from clap.jobs.commit_runs import RunCommit, commit_runs
from clap.jobs.run import JobResult, PromptJob, check_methods, job_identity, longest_first, plan_jobs, run_job_at
from clap.methods.settings import ClapSettings
from clap.partition.frames import (MERGED, EvalProtocol, ingested_only, read_partition, roadblocks_of,
                                   training_frame_counts)
from clap.partition.inputs import roadblock_keys
from clap.partition.oracle import write_oracle_partition, write_validation_split
from clap.planner.artifacts import PlannerRef
from clap.planner.data import scene_words
from clap.version import code_version
from tasks.cache import CatalogCache
from tasks.policy import retry_on_io_error
from tasks.workers import run_in_worker


def _code() -> str:
    # this module and everything it imports, found from the import graph (clap/version.py)
    return code_version(__name__)


@dataclass(frozen=True, slots=True)
class RunPlan:
    roadblocks: tuple[str, ...]
    notice: dict[str, list[str]]  # roadblock -> hint words
    jobs: tuple[PromptJob, ...]
    # roadblock -> content key of what its jobs read (clap/partition/inputs.py): its logs, its partition rows
    # and, under the validation protocol, its roles; and of its edits, for the jobs that read them
    inputs: dict[str, str] = dataclasses.field(default_factory=dict)
    edit_inputs: dict[str, str] = dataclasses.field(default_factory=dict)

    def job_inputs(self, job: PromptJob, settings: ClapSettings) -> str:
        """The content key of one job's inputs: its roadblock's, or every roadblock's for the merged scope."""
        scope = sorted(self.roadblocks) if job.scope == MERGED else [job.scope]
        keys = [self.inputs[rb] for rb in scope]
        if _reads_edits(job, settings):
            keys += [self.edit_inputs[rb] for rb in scope]
        return stable_hash(keys, length=32)


@task(retry_condition_fn=retry_on_io_error, retries=2, retry_delay_seconds=2)
def build_partition(catalog_root: str, oracle: str) -> int:
    # idempotent by content key inside: an unchanged oracle writes nothing
    return write_oracle_partition(Catalog(catalog_root), oracle, _code())


@task(retry_condition_fn=retry_on_io_error, retries=2, retry_delay_seconds=2)
def build_validation_split(catalog_root: str, partition_version: int, source: str = "oracle") -> int:
    return write_validation_split(Catalog(catalog_root), partition_version, _code(), source)


@task
def plan_run(catalog_root: str, planner: PlannerRef, partition_version: int, geofence: str,
             methods: tuple[str, ...], seeds: tuple[int, ...], protocol: EvalProtocol, labels: str = "oracle",
             eval_labels: str = "oracle", eval_views: tuple[str, ...] = ("clear",)) -> RunPlan:
    cat = Catalog(catalog_root)
    # a method the backbone cannot run is refused here, before any job trains
    check_methods(planner, list(methods))
    roles = cat.read_table("validation_split").to_pandas() if protocol == "validation" else None
    partition = ingested_only(cat, read_partition(cat, partition_version, labels))
    roadblocks = roadblocks_of(partition, roles)
    if eval_labels != labels:
        # held-out frames are labelled by another source: only roadblocks it labels can be evaluated
        held = read_partition(cat, partition_version, eval_labels)
        held = held[held.split == ("test" if protocol == "test" else "trainval")]
        roadblocks = [rb for rb in roadblocks if rb in set(held.roadblock_id)]
    if not roadblocks:
        need = ("both challenging and normal frames in its train role and a held-out traversal (two trainval "
                "traversals at least)" if protocol == "validation" else "both challenging and normal trainval frames")
        raise ClapError(f"no roadblock of partition v{partition_version} (source {labels}) can be trained under "
                        f"the {protocol} protocol: each needs {need}"
                        + (f", and held-out frames labelled by {eval_labels}" if eval_labels != labels else ""))
    notice = words_for_roadblocks({rb: k for rb, k in scene_words(geofence).items() if rb in roadblocks},
                                  notice_hints())
    jobs = longest_first(plan_jobs(roadblocks, list(methods), list(seeds), protocol, labels, eval_labels,
                                   eval_views),
                         {rb: n for rb, n in training_frame_counts(partition, roles).items() if rb in roadblocks})
    sources = tuple(sorted({labels, eval_labels}))
    inputs = roadblock_keys(cat, roadblocks, ("trainval", "test"), sources, partition_version,
                            ("validation_split",) if protocol == "validation" else ())
    edits = roadblock_keys(cat, roadblocks, (), (), None, ("augmented_frames",))
    return RunPlan(tuple(roadblocks), notice, tuple(jobs), inputs, edits)


def job_key(context, parameters) -> str:
    cat = Catalog(parameters["catalog_root"])
    job: PromptJob = parameters["job"]
    # the job's own roadblock's inputs (RunPlan.job_inputs), not the whole catalog's: a new log retrains the
    # roadblocks it drives through, and every other roadblock's job is read from the cache
    return "clap-job-" + job_identity(job, parameters["settings"]).key(
        parameters["planner"].backbone_hash, parameters.get("inputs"), sorted(parameters["roadblocks"]) if job.scope == MERGED else None,
        parameters["notice"] if job.method == "notice" else None,
        file_digest(NOTICE_FILE) if job.method == "notice" else None, _code(), cat.instance_id(),
        # the map the plans are checked against enters by content (extended only when there is one: the keys of
        # runs without one stay as they were)
        *([file_digest(parameters["drivable_area"])] if parameters.get("drivable_area") else []))


def _reads_edits(job: PromptJob, settings: ClapSettings) -> bool:
    return bool(job.settings(settings).train_conditions) or any(v.endswith("/edited") for v in job.eval_views)


@task(task_run_name="{job.method}-{job.scope}-seed{job.seed}", cache_policy=CatalogCache(cache_key_fn=job_key),
      persist_result=True, retry_condition_fn=retry_on_io_error, retries=2, retry_delay_seconds=2)
def train_and_evaluate(catalog_root: str, planner: PlannerRef, job: PromptJob, settings: ClapSettings,
                       partition_version: int, validation_version: int | None, roadblocks: tuple[str, ...],
                       notice: dict[str, list[str]], inputs: str = "", drivable_area: str | None = None) -> JobResult:
    """``inputs``: the content key of what the job reads (RunPlan.job_inputs); only its cache key uses it.
    ``drivable_area``: the GeoJSON of road surfaces the plans are checked against (None: not checked)."""
    return run_in_worker(run_job_at, catalog_root, planner, job, settings, partition_version, validation_version,
                         list(roadblocks), notice, drivable_area)


@task(retry_condition_fn=retry_on_io_error, retries=2, retry_delay_seconds=2)
def commit(catalog_root: str, results: list[JobResult], planner: PlannerRef, partition_version: int) -> RunCommit:
    # idempotent by content key inside: a rerun with the same results writes nothing
    return commit_runs(Catalog(catalog_root), results, planner, partition_version, _code())
