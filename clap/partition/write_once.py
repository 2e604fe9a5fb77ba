"""Commit a partition-stage table once per content: an unchanged input writes nothing and keeps its version."""

from __future__ import annotations

import pyarrow as pa

from clap.catalog import Catalog, Lineage


def write_once(catalog: Catalog, table: str, data: pa.Table, key: str, partition: dict[str, str], code: str,
               inputs: dict, producer: str | None = None) -> int:
    previous = catalog.latest_commit_for(table, partition)
    if previous is not None and previous.lineage.content_key == key:
        return previous.version
    lineage = Lineage(producer=producer or f"tasks.train.{table}", code_version=code, config_hash=key, inputs=inputs,
                      content_key=key, partition=partition)
    if partition:
        return catalog.write_table(table, data, lineage, replace_where=partition)
    return catalog.write_table(table, data, lineage)
