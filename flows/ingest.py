"""NAVSIM ingestion flow: one cached task per log file (the sources' and an inbox's of uploads), then one commit
of the split's tables."""

from __future__ import annotations

from dataclasses import dataclass

from prefect import flow, unmapped
from prefect.futures import as_completed, wait
from prefect.task_runners import ThreadPoolTaskRunner

from clap.catalog import Catalog
from clap.navsim.staging import IngestCommit
from clap.navsim.settings import IngestSettings
from clap.progress import progress
from orchestration.catalog_lease import holds_catalog
from orchestration.recovery import results_whole
from tasks.ingest import commit, find_logs, ingest_log


@dataclass(frozen=True, slots=True)
class IngestRun:
    commit: IngestCommit
    log_states: dict[str, str]  # log name -> final Prefect state name ("Cached", "Completed", "Failed")

    @property
    def cached(self) -> int:
        return sum(s == "Cached" for s in self.log_states.values())


# Unpickling is GIL-bound: more threads than cores only adds contention.
@flow(name="ingest", task_runner=ThreadPoolTaskRunner(max_workers=2), validate_parameters=False)
@holds_catalog()
def ingest_flow(navsim_root: str, settings: IngestSettings, catalog_root: str = "./data",
                show_progress: bool | None = None, inbox: str | None = None) -> IngestRun:
    found = find_logs(navsim_root, settings.split, inbox)
    logs = list(found.logs)
    futures = ingest_log.map(logs, settings=unmapped(settings), catalog_root=unmapped(catalog_root))
    with progress(f"ingest {settings.split}", len(logs), show_progress) as advance:
        for _ in as_completed(futures):
            advance()
    wait(futures)
    states = {log.log_name: f.state.name for log, f in zip(logs, futures)}
    failed = [log.log_name for log, f in zip(logs, futures) if not f.state.is_completed()]
    if failed:
        # No partial commit: a split's tables hold every log or stay at their previous version.
        raise RuntimeError(
            f"{len(failed)} of {len(logs)} log tasks failed ({', '.join(failed[:5])}); nothing committed. "
            "Rerun the same command: finished logs come from the cache."
        )
    catalog = Catalog(catalog_root)
    staged = results_whole(futures, lambda s: not all(catalog.has_file(ref) for _, ref in s.shards),
                           lambda i: ingest_log.with_options(refresh_cache=True).submit(logs[i], settings,
                                                                                        catalog_root))
    return IngestRun(commit=commit(staged, settings, catalog_root, navsim_root, inbox, found.shadowed),
                     log_states=states)
