"""Cache-key helpers shared by the tasks: catalog identity and the content of a table partition."""

from __future__ import annotations

from clap.catalog import Catalog
from clap.errors import ClapError


def partition_content(catalog: Catalog, table: str, split: str) -> str:
    """The content key of the newest commit of ``table`` for ``split`` (equal keys mean equal rows)."""
    record = catalog.latest_commit_for(table, {"split": split})
    if record is None:
        raise ClapError(f"{table} holds no split {split!r} yet under {catalog.root}")
    return record.lineage.content_key or str(record.version)
