"""A BatchStore over the catalog's ``label_batches`` table: a batch id is committed the moment its batch is
created, so a run that dies before polling finds it again instead of paying for a second batch."""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime, timezone

import pyarrow as pa

from clap.catalog import Catalog, Lineage


class CatalogBatchStore:
    def __init__(self, catalog: Catalog) -> None:
        self.catalog = catalog

    def _write(self, run_key: str, batch_id: str, state: str, n: int) -> None:
        row = {"run_key": run_key, "batch_id": batch_id, "state": state, "n_requests": n,
               "recorded_at": datetime.now(timezone.utc).isoformat(timespec="microseconds")}
        self.catalog.write_table("label_batches", pa.Table.from_pylist([row]),
                                 Lineage(producer="tasks.labeling.label_batch", code_version="", config_hash=run_key),
                                 mode="append")

    def pending(self, run_key: str) -> list[str]:
        if self.catalog.version("label_batches") is None:
            return []
        df = self.catalog.read_table("label_batches").to_pandas()
        df = df[df.run_key == run_key]
        done = set(df.batch_id[df.state == "collected"])
        return [b for b in df.sort_values("recorded_at").batch_id[df.state == "submitted"] if b not in done]

    def submitted(self, run_key: str, batch_id: str, custom_ids: Sequence[str]) -> None:
        self._write(run_key, batch_id, "submitted", len(custom_ids))

    def collected(self, run_key: str, batch_id: str) -> None:
        self._write(run_key, batch_id, "collected", 0)
