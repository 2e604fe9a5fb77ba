"""Per-roadblock content keys: what a roadblock's work (its edits, its prompt jobs) reads, so that a refresh with one
new log recomputes the roadblocks that log drives through and keeps every other one's results from the cache.

A roadblock's key combines, for each split, the keys of the logs its samples come from (each log's ingested shards:
its frames, camera listing and trajectories) and its rows of every partition source and table named. A catalog
ingested before logs had keys falls back to the whole split's content key, which is safe and coarse.
"""

from __future__ import annotations

import pandas as pd

from clap.catalog import Catalog
from clap.hashing import combine, stable_hash

# row columns that decide a roadblock's work, per table (the rest is bookkeeping: versions, times, paths)
_ROW_COLUMNS = {
    "partition": ("token", "split", "is_challenging", "fine_label"),
    "validation_split": ("token", "role"),
    "augmented_frames": ("token", "split", "condition", "edit_key", "status", "edit_root"),
}


def _rows_digest(rows: pd.DataFrame, columns: tuple[str, ...]) -> str:
    if rows.empty:
        return "empty"
    rows = rows.loc[:, list(columns)].sort_values(list(columns[:2])).astype(str)
    return stable_hash(pd.util.hash_pandas_object(rows, index=False).tolist(), length=32)


def _split_logs(catalog: Catalog, split: str) -> tuple[dict[str, str] | None, str]:
    """The split's per-log keys (None when its commit predates them) and its whole content key."""
    record = catalog.latest_commit_for("samples", {"split": split})
    if record is None or record.lineage is None:
        return None, f"samples/{split}@none"
    return record.lineage.extra.get("log_keys"), record.lineage.content_key or f"samples@{record.version}"


def roadblock_keys(catalog: Catalog, roadblocks: list[str] | tuple[str, ...],
                   splits: tuple[str, ...] = ("trainval", "test"),
                   sources: tuple[str, ...] = (), partition_version: int | None = None,
                   tables: tuple[str, ...] = ()) -> dict[str, str]:
    """One content key per roadblock over its samples' logs in ``splits``, its rows of each partition ``source``
    (as of ``partition_version``) and its rows of each of ``tables`` (validation_split, augmented_frames)."""
    parts: dict[str, list[str]] = {rb: [] for rb in roadblocks}
    samples = catalog.read_table("samples", columns=["split", "log_name", "roadblock_id"]).to_pandas()
    for split in splits:
        log_keys, whole = _split_logs(catalog, split)
        here = samples[(samples.split == split) & samples.roadblock_id.isin(parts)]
        logs = here.groupby("roadblock_id").log_name.unique()
        for rb in parts:
            names = sorted(logs.get(rb, []))
            if log_keys is None or any(n not in log_keys for n in names):
                parts[rb].append(f"{split}:{whole}")
            else:
                parts[rb].append(f"{split}:" + combine(f"{n}:{log_keys[n]}" for n in names))
    if sources:
        part = catalog.read_table("partition", version=partition_version).to_pandas()
        for source in sources:
            mine = part[part.source == source]
            by_rb = dict(tuple(mine.groupby("roadblock_id")))
            for rb in parts:
                parts[rb].append(f"partition/{source}:" + _rows_digest(by_rb.get(rb, mine.iloc[:0]),
                                                                      _ROW_COLUMNS["partition"]))
    for table in tables:
        if catalog.version(table) is None:
            for rb in parts:
                parts[rb].append(f"{table}:none")
            continue
        rows = catalog.read_table(table).to_pandas()
        by_rb = dict(tuple(rows.groupby("roadblock_id")))
        for rb in parts:
            parts[rb].append(f"{table}:" + _rows_digest(by_rb.get(rb, rows.iloc[:0]), _ROW_COLUMNS[table]))
    return {rb: combine(p) for rb, p in parts.items()}
