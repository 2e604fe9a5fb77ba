"""Partition flow: a labeler's segments -> validation, coherence, fine labels -> the ``partition`` rows of that
source (and ``partition_decisions``)."""

from __future__ import annotations

from prefect import flow

from clap.partition.settings import PartitionSettings
from orchestration.catalog_lease import holds_catalog
from tasks.partition import PartitionBuild, build_label_partition


@flow(name="partition", validate_parameters=False)
@holds_catalog()
def partition_flow(catalog_root: str, source: str, backbone_hash: str,
                   settings: PartitionSettings = PartitionSettings()) -> PartitionBuild:
    return build_label_partition(catalog_root, source, backbone_hash, settings)
