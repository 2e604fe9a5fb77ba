"""Augmentation flow: one task per split x roadblock (each edits every condition), then one commit."""

from __future__ import annotations

from dataclasses import dataclass

from prefect import flow
from prefect.futures import as_completed, wait
from prefect.task_runners import ThreadPoolTaskRunner

from clap.augment.editors import EditorSpec
from clap.augment.settings import AugmentSettings
from clap.augment.stage import StageCounts
from clap.augment.sources import roadblocks_with_labels
from clap.augment.store import staged_rows_whole
from clap.catalog import Catalog
from clap.progress import progress
from orchestration.catalog_lease import holds_catalog
from orchestration.recovery import results_whole
from tasks.augment import AugmentShard, augment_roadblock, commit_augmented, roadblock_inputs


@dataclass(frozen=True, slots=True)
class AugmentRun:
    version: int
    committed: bool  # False: the table already held exactly these rows
    counts: StageCounts
    shards: tuple[AugmentShard, ...]
    states: tuple[str, ...] = ()  # each shard's task state (Cached: read from the cache, nothing edited)


# two threads keep the two worker processes busy (tasks/workers.py); a GPU editor runs its tasks one at a time
@flow(name="augment", task_runner=ThreadPoolTaskRunner(max_workers=2), validate_parameters=False)
@holds_catalog()
def augment_flow(catalog_root: str, spec: EditorSpec, settings: AugmentSettings,
                 splits: tuple[str, ...] = ("trainval", "test"), roadblocks: tuple[str, ...] | None = None,
                 labels: str | None = "oracle", show_progress: bool | None = None) -> AugmentRun:
    """Edit every sample of ``roadblocks`` (default: those ``labels`` partitions) in ``splits``."""
    cat = Catalog(catalog_root)
    partition_version = cat.version("partition") if labels else None
    work = [(split, rb) for split in splits
            for rb in (roadblocks if roadblocks is not None else roadblocks_with_labels(cat, labels, split))]
    keys = {split: roadblock_inputs(catalog_root, split, tuple(rb for s, rb in work if s == split), labels,
                                    partition_version) for split in splits}
    futures = []
    with progress(f"augment ({spec.kind}: {', '.join(settings.conditions)})", len(work), show_progress) as advance:
        for split, rb in work:
            futures.append(augment_roadblock.submit(catalog_root, spec, settings, split, rb, labels,
                                                    partition_version, keys[split][rb]))
            if spec.kind != "classical":  # a GPU editor: one task at a time, in this process
                futures[-1].wait()
                advance()
        if spec.kind == "classical":
            for _ in as_completed(futures):
                advance()
    # as_completed may yield a Dask future whose state the API has not caught up with: wait() reads each final state
    wait(futures)
    failed = [f for f in futures if not f.state.is_completed()]
    if failed:
        raise RuntimeError(f"{len(failed)} of {len(futures)} augmentation tasks failed; nothing committed. First "
                           f"failure: {failed[0].state.message}. Rerun: finished roadblocks come from the cache.")
    shards = results_whole(futures, lambda s: s.rows is not None and not staged_rows_whole(cat, s.rows),
                           lambda i: augment_roadblock.with_options(refresh_cache=True).submit(
                               catalog_root, spec, settings, *work[i], labels, partition_version,
                               keys[work[i][0]][work[i][1]]))
    # a task answered from Prefect's cache did no work this run: its edits count as cached
    counts = [StageCounts(cached=s.counts.edited + s.counts.cached) if f.state.name == "Cached" else s.counts
              for f, s in zip(futures, shards)]
    version, committed = commit_augmented(catalog_root, shards)
    total = sum(counts, StageCounts())
    return AugmentRun(version, committed, total, tuple(shards), tuple(f.state.name for f in futures))
