"""A BatchStore over the catalog's ``label_batches`` table: a batch's intent is committed before its create is sent
and its id the moment the create returns, so a run that dies anywhere before its answers are committed finds the
batch again instead of paying twice.

Rows, appended: ``intent`` (the run key, the custom_ids, the count, the time), then ``submitted`` with the batch id
and the intent's id, or ``void`` when the create made no batch; ``collected`` once the answers read from the batch
are committed (``mark_collected``, called by the flow after the labeling tables' commit). Until then a batch stays
pending, and a rerun reads its results again (the API keeps them for 29 days); an intent with neither a batch id nor
a void mark is looked for through the API by the next run (clap.labeling.batch).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timezone

import pandas as pd
import pyarrow as pa

from clap.catalog import Catalog, Lineage
from clap.labeling.base import BatchIntent


@dataclass(frozen=True, slots=True)
class PendingRun:
    """A batch run an earlier run left unfinished: batches not collected, or intents not resolved."""

    run_key: str
    route_ids: tuple[str, ...]  # the run's routes, so a later run can finish it
    batch_ids: tuple[str, ...]  # submitted, not collected
    open_intents: int  # intents with neither a batch id nor a void mark
    budget_key: str | None  # whose budget paid for it (label_usage.budget_key of its answers)


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="microseconds")


class CatalogBatchStore:
    """``route_ids``: this run's routes, stored with each intent and batch. ``budget_key``: the budget the run
    spends (a refresh's, across its reruns), stored likewise so the answers of a batch another run collects are
    charged to the budget that paid for them."""

    def __init__(self, catalog: Catalog, route_ids: Sequence[str] = (), budget_key: str | None = None) -> None:
        self.catalog = catalog
        self.route_ids = sorted(route_ids)  # a set: the same order whichever run records it
        self.budget_key = budget_key
        self.read: list[tuple[str, str]] = []  # (run key, batch id) read in this run, not yet marked collected
        self._intent_routes: dict[str, list[str]] = {}  # intent id -> the routes its run recorded with it

    def _write(self, rows: list[dict]) -> None:
        at = _now()
        base = {"batch_id": None, "intent_id": None, "n_requests": 0, "custom_ids": None, "route_ids": None,
                "budget_key": self.budget_key, "recorded_at": at}
        self.catalog.write_table("label_batches", pa.Table.from_pylist([{**base, **r} for r in rows]),
                                 Lineage(producer="tasks.labeling.label_batch", code_version="",
                                         config_hash=rows[0]["run_key"]), mode="append")

    def _rows(self) -> pd.DataFrame | None:
        if self.catalog.version("label_batches") is None:
            return None
        return self.catalog.read_table("label_batches").to_pandas().sort_values("recorded_at", kind="stable")

    def pending(self, run_key: str) -> list[str]:
        df = self._rows()
        if df is None:
            return []
        df = df[df.run_key == run_key]
        done = set(df.batch_id[df.state == "collected"])
        return [b for b in df.batch_id[df.state == "submitted"] if b not in done]

    def open_intents(self, run_key: str) -> list[BatchIntent]:
        df = self._rows()
        if df is None:
            return []
        df = df[df.run_key == run_key]
        self._intent_routes.update({i: list(r) for i, r in zip(df.intent_id, df.route_ids)
                                    if isinstance(i, str) and r is not None})
        return _open_intents(df)

    def known_batches(self) -> set[str]:
        df = self._rows()
        return set() if df is None else set(df.batch_id.dropna())

    def pending_runs(self) -> list[PendingRun]:
        """Every run with a batch submitted and never collected, or an intent never resolved; oldest first."""
        df = self._rows()
        if df is None:
            return []
        done = set(df.batch_id[df.state == "collected"])
        resolved = set(df.intent_id[df.state.isin(("submitted", "void"))].dropna())
        open_batch = (df.state == "submitted") & ~df.batch_id.isin(done)
        open_intent = (df.state == "intent") & ~df.intent_id.isin(resolved)
        out = []
        for key, g in df[open_batch | open_intent].groupby("run_key", sort=False):
            keys = [k for k in g.budget_key if isinstance(k, str)]
            out.append(PendingRun(key, tuple(sorted({r for ids in g.route_ids if ids is not None for r in ids})),
                                  tuple(g.batch_id[g.state == "submitted"]), int((g.state == "intent").sum()),
                                  keys[0] if keys else None))
        return out

    def intend(self, run_key: str, intent: BatchIntent) -> None:
        self._write([{"run_key": run_key, "state": "intent", "intent_id": intent.intent_id,
                      "n_requests": len(intent.custom_ids), "custom_ids": list(intent.custom_ids),
                      "route_ids": self.route_ids, "recorded_at": intent.at.isoformat(timespec="microseconds")}])

    def submitted(self, run_key: str, batch_id: str, custom_ids: Sequence[str], intent_id: str | None = None) -> None:
        # an adopted batch keeps the routes its own run recorded, not those of the run that found it
        routes = self._intent_routes.get(intent_id, self.route_ids) if intent_id is not None else self.route_ids
        self._write([{"run_key": run_key, "batch_id": batch_id, "state": "submitted", "intent_id": intent_id,
                      "n_requests": len(custom_ids), "route_ids": routes}])

    def void(self, run_key: str, intent_id: str) -> None:
        self._write([{"run_key": run_key, "state": "void", "intent_id": intent_id}])

    def collected(self, run_key: str, batch_id: str) -> None:
        self.read.append((run_key, batch_id))  # marked once the answers are committed: mark_collected

    def mark_collected(self, read: Sequence[tuple[str, str]]) -> None:
        if read:
            self._write([{"run_key": k, "batch_id": b, "state": "collected"} for k, b in read])


def _open_intents(df: pd.DataFrame) -> list[BatchIntent]:
    resolved = set(df.intent_id[df.state.isin(("submitted", "void"))].dropna())
    return [BatchIntent(row.intent_id, tuple(row.custom_ids), datetime.fromisoformat(row.recorded_at))
            for row in df[(df.state == "intent") & ~df.intent_id.isin(resolved)].itertuples(index=False)]
