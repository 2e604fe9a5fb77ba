"""A BatchStore over the catalog's ``label_batches`` table: a batch id is committed the moment its batch is
created, so a run that dies before its answers are committed finds the batch again instead of paying twice.

A batch is marked collected only after the answers read from it are committed (``mark_collected``, called by the
flow after the labeling tables' commit): until then it stays pending, and a rerun reads its results again (the API
keeps them for 29 days).
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime, timezone

import pyarrow as pa

from clap.catalog import Catalog, Lineage


class CatalogBatchStore:
    def __init__(self, catalog: Catalog, route_ids: Sequence[str] = ()) -> None:
        self.catalog = catalog
        self.route_ids = list(route_ids)  # the run's routes, stored with each batch so a later run can finish it
        self.read: list[tuple[str, str]] = []  # (run key, batch id) read in this run, not yet marked collected

    def _write(self, rows: list[dict]) -> None:
        at = datetime.now(timezone.utc).isoformat(timespec="microseconds")
        self.catalog.write_table("label_batches", pa.Table.from_pylist([{**r, "recorded_at": at} for r in rows]),
                                 Lineage(producer="tasks.labeling.label_batch", code_version="",
                                         config_hash=rows[0]["run_key"]), mode="append")

    def _rows(self):
        if self.catalog.version("label_batches") is None:
            return None
        return self.catalog.read_table("label_batches").to_pandas()

    def pending(self, run_key: str) -> list[str]:
        df = self._rows()
        if df is None:
            return []
        df = df[df.run_key == run_key].sort_values("recorded_at")
        done = set(df.batch_id[df.state == "collected"])
        return [b for b in df.batch_id[df.state == "submitted"] if b not in done]

    def pending_runs(self) -> list[tuple[str, list[str], list[str]]]:
        """(run key, route ids, pending batch ids) of every run with a batch submitted and never collected, oldest
        first."""
        df = self._rows()
        if df is None:
            return []
        done = set(df.batch_id[df.state == "collected"])
        open_ = df[(df.state == "submitted") & ~df.batch_id.isin(done)].sort_values("recorded_at")
        return [(key, sorted({r for ids in g.route_ids if ids is not None for r in ids}), list(g.batch_id))
                for key, g in open_.groupby("run_key", sort=False)]

    def submitted(self, run_key: str, batch_id: str, custom_ids: Sequence[str]) -> None:
        self._write([{"run_key": run_key, "batch_id": batch_id, "state": "submitted",
                      "n_requests": len(custom_ids), "route_ids": self.route_ids}])

    def collected(self, run_key: str, batch_id: str) -> None:
        self.read.append((run_key, batch_id))  # marked once the answers are committed: mark_collected

    def mark_collected(self, read: Sequence[tuple[str, str]]) -> None:
        if read:
            self._write([{"run_key": k, "batch_id": b, "state": "collected", "n_requests": 0, "route_ids": None}
                         for k, b in read])
