"""Prefect tasks of augmentation: one per split x roadblock (every condition), one commit per run."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from prefect import task

from clap.augment.editors import EditorSpec, make_editor
from clap.augment.instructions import AUGMENT_FILE
from clap.augment.settings import AugmentSettings
from clap.augment.sources import edit_sources
from clap.augment.stage import StageCounts, augment_frames
from clap.augment.store import commit_rows, current_rows, stage_rows
from clap.catalog import Catalog, FileRef
from clap.hashing import file_digest, stable_hash
from clap.partition.inputs import roadblock_keys
from clap.version import code_version
from tasks.cache import CatalogCache, partition_content
from tasks.policy import retry_on_io_error
from tasks.workers import run_in_worker


def _code() -> str:
    return code_version(__name__)


@dataclass(frozen=True, slots=True)
class AugmentShard:
    split: str
    roadblock_id: str
    rows: FileRef | None  # staged rows (None: the roadblock had no samples)
    counts: StageCounts


def _editor_inputs(spec: EditorSpec) -> list:
    """What decides an editor's output besides its spec's text: the instruction file (qwen reads it) and the
    model folder's digest (its configs and weight files' names and sizes)."""
    if spec.kind != "qwen":
        return []
    from clap.augment.qwen import model_digest

    return [file_digest(spec.instructions or AUGMENT_FILE), model_digest(spec.model_dir)]


def augment_key(context, parameters) -> str:
    cat = Catalog(parameters["catalog_root"])
    split = parameters["split"]
    # the roadblock's own inputs (its logs, its label rows: roadblock_inputs), not the split's: a new log re-edits
    # the roadblocks it drives through, and every other roadblock's task is read from the cache
    scope = parameters.get("inputs") or [partition_content(cat, "frames", split),
                                         partition_content(cat, "samples", split), cat.version("partition"),
                                         parameters["partition_version"]]
    return "augment-" + stable_hash(
        scope, parameters["labels"], split,
        parameters["roadblock_id"], dataclasses.asdict(parameters["spec"]), _editor_inputs(parameters["spec"]),
        dataclasses.asdict(parameters["settings"]), _code(), cat.instance_id(), length=32)


# Cached on its inputs; inside, every edit is also keyed on its source pixels and the editor's fingerprint, so a
# task that runs again (a changed label, a new code version) edits only what changed. A timeout is no use here:
# it cannot interrupt the editor's native code.
@task(task_run_name="augment-{split}-{roadblock_id}", cache_policy=CatalogCache(cache_key_fn=augment_key),
      persist_result=True, retries=2, retry_delay_seconds=2, retry_condition_fn=retry_on_io_error)
def augment_roadblock(catalog_root: str, spec: EditorSpec, settings: AugmentSettings, split: str, roadblock_id: str,
                      labels: str | None, partition_version: int | None, inputs: str = "") -> AugmentShard:
    """``inputs``: the roadblock's content key (roadblock_inputs); only the cache key reads it."""
    args = (catalog_root, spec, settings, split, roadblock_id, labels, partition_version)
    # the classical editor and the gate are CPU-bound Python around OpenCV: one worker process per core; a GPU
    # editor stays in this process, so its weights are loaded once
    if spec.kind == "classical":
        return run_in_worker(augment_at, *args)
    return augment_at(*args)


def augment_at(catalog_root: str, spec: EditorSpec, settings: AugmentSettings, split: str, roadblock_id: str,
               labels: str | None, partition_version: int | None) -> AugmentShard:
    """One roadblock of one split, every condition, from plain picklable arguments (a worker's entry point)."""
    cat = Catalog(catalog_root)
    editor = make_editor(spec)
    sources = edit_sources(cat, split, [roadblock_id], labels, partition_version)
    rows, counts = augment_frames(catalog_root, sources, editor, settings, current_rows(cat, editor.name))
    return AugmentShard(split, roadblock_id, stage_rows(cat, rows) if rows else None, counts)


@task(retries=2, retry_delay_seconds=2, retry_condition_fn=retry_on_io_error)
def roadblock_inputs(catalog_root: str, split: str, roadblocks: tuple[str, ...], labels: str | None,
                     partition_version: int | None) -> dict[str, str]:
    # not cached: it reads the catalog's current state, which is what the keys are of
    return roadblock_keys(Catalog(catalog_root), roadblocks, (split,), (labels,) if labels else (), partition_version)


@task(retries=2, retry_delay_seconds=2, retry_condition_fn=retry_on_io_error)
def commit_augmented(catalog_root: str, shards: list[AugmentShard]) -> tuple[int, bool]:
    # not cached: idempotent by content (an unchanged table is not written again)
    cat = Catalog(catalog_root)
    inputs = {"frames": cat.version("frames"), "samples": cat.version("samples"), "partition": cat.version("partition")}
    return commit_rows(cat, [s.rows for s in shards if s.rows is not None], _code(), inputs)
