"""Prefect task of the labeler partition: validation, coherence and fine labels over a labeler's segments."""

from __future__ import annotations

from dataclasses import dataclass

from prefect import task

from clap.catalog import Catalog
from clap.partition.build import write_label_partition
from clap.partition.settings import PartitionSettings
from clap.version import code_version
from tasks.policy import retry_on_io_error


def _code() -> str:
    return code_version(__name__)


@dataclass(frozen=True, slots=True)
class PartitionBuild:
    version: int
    rebuilt: bool  # False: the inputs were unchanged and nothing was written
    counts: dict[str, int]  # frames, proposed, removed_validation, removed_coherence, challenging


# idempotent by content key inside (clap.partition.build): unchanged segments, predictions and settings write
# nothing; the work is a few pandas passes over the routes, so one task serves every roadblock
@task(task_run_name="partition-{source}", retries=2, retry_delay_seconds=2, retry_condition_fn=retry_on_io_error)
def build_label_partition(catalog_root: str, source: str, backbone_hash: str,
                          settings: PartitionSettings) -> PartitionBuild:
    version, built = write_label_partition(Catalog(catalog_root), source, backbone_hash, settings, _code())
    return PartitionBuild(version, built is not None, built.counts if built is not None else {})


# Not cached: it only reads two tables and takes a second.
@task(retries=2, retry_delay_seconds=2, retry_condition_fn=retry_on_io_error)
def partition_report(catalog_root: str, source: str, reference: str = "oracle") -> dict:
    from clap.partition.quality import partition_report as report

    return report(Catalog(catalog_root), source, reference).as_json()
