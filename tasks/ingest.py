"""Prefect tasks of the ingestion stage."""

from __future__ import annotations

from pathlib import Path

from prefect import task

from clap.catalog import Catalog
from clap.hashing import stable_hash
from clap.navsim.staging import IngestCommit, StagedLog, commit_ingest, ingest_config_hash, stage_log
from clap.navsim.discover import LogRef, SplitLogs, discover_split
from clap.navsim.roadblocks import make_strategy
from clap.navsim.settings import IngestSettings
from clap.version import code_version
from tasks.cache import CatalogCache
from tasks.policy import retry_on_io_error

# No timeout_seconds here: these tasks run in worker threads doing blocking file
# I/O, which a Prefect timeout cannot interrupt (it only warns on every run).
# Tasks that call services get client-side timeouts instead.


def _code() -> str:
    # this module and everything it imports, found from the import graph (clap/version.py)
    return code_version(__name__)


def _strategy(settings: IngestSettings):
    return make_strategy(settings.strategy, settings.geofence)


def log_cache_key(context, parameters) -> str:
    """Log content (pickle + camera listing) x config x code x catalog instance."""
    settings: IngestSettings = parameters["settings"]
    log: LogRef = parameters["log"]
    catalog = Catalog(parameters["catalog_root"])
    return "ingest-log-" + stable_hash(
        log.fingerprint, log.navsim_root, log.split, log.log_name, ingest_config_hash(settings, _strategy(settings)),
        _code(), catalog.instance_id(), length=32,
    )


@task(retries=2, retry_delay_seconds=[1, 4], retry_condition_fn=retry_on_io_error)
def find_logs(navsim_root: str, split: str, inbox: str | None = None) -> SplitLogs:
    return discover_split(navsim_root, split, inbox)


@task(
    task_run_name="ingest-{log.log_name}",
    cache_policy=CatalogCache(cache_key_fn=log_cache_key),
    persist_result=True,
    retries=2,
    retry_delay_seconds=[1, 4],
    retry_condition_fn=retry_on_io_error,
)
def ingest_log(log: LogRef, settings: IngestSettings, catalog_root: str) -> StagedLog:
    return stage_log(Catalog(catalog_root), log, settings, _strategy(settings))


@task(retries=2, retry_delay_seconds=[2, 8], retry_condition_fn=retry_on_io_error)
def commit(staged: list[StagedLog], settings: IngestSettings, catalog_root: str, navsim_root: str,
           inbox: str | None = None, shadowed: tuple = ()) -> IngestCommit:
    # Not cached by Prefect: the commit itself is idempotent on its content key,
    # which survives a lost result store and sees the catalog's real state.
    return commit_ingest(
        Catalog(catalog_root), staged, settings,
        config_hash=ingest_config_hash(settings, _strategy(settings)),
        code_version=_code(),
        navsim_root=str(Path(navsim_root).resolve()),
        inbox=None if inbox is None else str(Path(inbox).resolve()),
        shadowed=tuple(shadowed),
    )
