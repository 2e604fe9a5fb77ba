"""The ``augmented_frames`` table: the current rows (the edit cache), staged task shards, and the one commit.

Each task stages its rows as a Parquet file (content-addressed, so a commit that fails leaves them to retry); the
commit replaces the rows of the (editor, split, condition, token) cells the run covered and keeps every other row,
and writes nothing when the table would not change.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from clap.augment.settings import EDITED_CAMERAS
from clap.catalog import AUGMENTED_ROOT, Catalog, FileRef, Lineage
from clap.hashing import stable_hash

TABLE = "augmented_frames"


def _schema(catalog: Catalog) -> pa.Schema:
    return catalog._table_spec(TABLE).schema


def current_rows(catalog: Catalog, editor: str | None = None) -> pd.DataFrame:
    """The table's rows (of one editor), empty with the table's columns when it was never written."""
    if catalog.version(TABLE) is None:
        return _schema(catalog).empty_table().to_pandas()
    flt = pads.field("editor") == editor if editor is not None else None
    return catalog.read_table(TABLE, filter=flt).to_pandas()


def stage_rows(catalog: Catalog, rows: list[dict]) -> FileRef:
    table = pa.Table.from_pylist(rows, schema=_schema(catalog))
    sink = io.BytesIO()
    pq.write_table(table, sink)
    return catalog.put_file("augment_shards", sink.getvalue(), "parquet")


def staged_rows_whole(catalog: Catalog, ref: FileRef) -> bool:
    """The staged shard and every edited image its rows name are there (a repair may have removed the files of a
    run that died before its commit, which the task cache still names)."""
    if not catalog.has_file(ref):
        return False
    rows = read_staged(catalog, ref)
    base = Path(catalog.root) / AUGMENTED_ROOT
    return all((base / p).is_file() for c in EDITED_CAMERAS for p in rows[c] if isinstance(p, str))


def read_staged(catalog: Catalog, ref: FileRef) -> pd.DataFrame:
    return pq.read_table(io.BytesIO(catalog.read_file(ref))).to_pandas()


def _content_key(df: pd.DataFrame) -> str:
    cols = ["editor", "split", "condition", "token", "edit_key", "status", "partition_source", "is_challenging",
            "fine_label", "roadblock_id", "route_id"]
    ordered = df.sort_values(["editor", "split", "condition", "token"])[cols]
    return stable_hash([[None if pd.isna(v) else v for v in row] for row in ordered.itertuples(index=False)],
                       length=32)


def commit_rows(catalog: Catalog, shards: Sequence[FileRef], code: str, inputs: dict) -> tuple[int, bool]:
    """Merge the staged shards into the table; returns (version, whether a commit was written)."""
    new = pd.concat([read_staged(catalog, ref) for ref in shards], ignore_index=True) if shards else None
    old = current_rows(catalog)
    if new is None or new.empty:
        merged = old
    else:
        cells = set(zip(new.editor, new.split, new.condition, new.token))
        keep = [cell not in cells for cell in zip(old.editor, old.split, old.condition, old.token)]
        merged = pd.concat([old[keep], new], ignore_index=True) if len(old) else new
    key = _content_key(merged)
    previous = catalog.latest_commit_for(TABLE, {})
    if previous is not None and previous.lineage.content_key == key:
        return previous.version, False
    merged = merged.sort_values(["editor", "split", "condition", "log_name", "timestamp_us"]).reset_index(drop=True)
    table = pa.Table.from_pandas(merged, schema=_schema(catalog), preserve_index=False)
    lineage = Lineage(producer="tasks.augment.commit_augmented", code_version=code, config_hash=key, inputs=inputs,
                      content_key=key, partition={}, staged=tuple(ref.path for ref in shards))
    return catalog.write_table(TABLE, table, lineage), True
