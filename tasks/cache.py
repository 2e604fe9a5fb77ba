"""Cache helpers shared by the tasks: catalog identity, the content of a table partition, and the cache policy that
keeps a task's results and cache records with its catalog (tasks/results.py)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from prefect.cache_policies import CacheKeyFnPolicy

from clap.catalog import Catalog
from clap.errors import ClapError
from tasks.results import catalog_results


def partition_content(catalog: Catalog, table: str, split: str) -> str:
    """The content key of the newest commit of ``table`` for ``split`` (equal keys mean equal rows)."""
    record = catalog.latest_commit_for(table, {"split": split})
    if record is None:
        raise ClapError(f"{table} holds no split {split!r} yet under {catalog.root}")
    return record.lineage.content_key or str(record.version)


@dataclass
class CatalogCache(CacheKeyFnPolicy):
    """A key function's cache, looked up in and written to the results of the task's ``catalog_root`` argument.

    Prefect builds a task run's result store before it computes the key, from the flow's store or the process's
    settings, neither of which knows the catalog; computing the key is the first moment the task's arguments are
    known. The transaction that then looks the key up, and writes the result, uses this very store object (the run
    context's), so pointing it at the catalog here puts both the lookup and the write there, on whichever worker
    or machine runs the task."""

    def compute_key(self, task_ctx: Any, inputs: dict[str, Any], flow_parameters: dict[str, Any],
                    **kwargs: Any) -> str | None:
        task_ctx.result_store.result_storage = catalog_results(inputs["catalog_root"])
        return super().compute_key(task_ctx, inputs, flow_parameters, **kwargs)
