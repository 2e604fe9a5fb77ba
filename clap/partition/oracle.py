"""The partition a CLAP run trains from, and the validation split carved from its trainval pool.

Nothing downstream may depend on where a partition came from: here it is built
from the world's oracle labels (source ``oracle``); the labeling pipeline writes
the same columns with its own source.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.dataset as pads

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.hashing import file_digest, stable_hash
from clap.partition.write_once import write_once
from clap.version import code_version


def partition_from_oracle(oracle_path: str | Path, scenario_only: bool = True) -> pa.Table:
    """Rows of the scenario roadblocks (or all roadblocks) of every split, labelled by the oracle."""
    oracle = pd.read_parquet(oracle_path)
    if scenario_only:
        oracle = oracle[oracle.scenario != "ordinary"]
    return pa.table({
        "token": oracle.token.tolist(), "roadblock_id": oracle.roadblock_id.tolist(), "split": oracle.split.tolist(),
        "is_challenging": oracle.is_challenging.astype(bool).tolist(),
        "fine_label": [f if isinstance(f, str) else None for f in oracle.fine_label],
        "source": ["oracle"] * len(oracle),
    })


def validation_split(partition: pd.DataFrame, samples: pd.DataFrame) -> pa.Table:
    """Per roadblock, hold out every trainval sample of one traversal (the last log by name) as validation.

    A traversal, not a single 14-frame route, is held out: routes of one traversal
    are consecutive seconds of the same drive and would leak into each other.
    """
    pool = partition[partition.split == "trainval"].merge(samples[["token", "log_name"]], on="token")
    rows = []
    for rb, frames in pool.groupby("roadblock_id", sort=True):
        logs = sorted(frames.log_name.unique())
        held = logs[-1] if len(logs) > 1 else None
        for token, log in zip(frames.token, frames.log_name):
            rows.append((token, rb, "val" if log == held else "train"))
    return pa.table({"token": [r[0] for r in rows], "roadblock_id": [r[1] for r in rows],
                     "role": [r[2] for r in rows]})


def write_oracle_partition(catalog: Catalog, oracle_path: str | Path, code: str) -> int:
    """The oracle's partition as the ``partition`` table's ``oracle`` source; unchanged input writes nothing."""
    # keyed on what shapes the rows (the oracle and this module), not on the caller's wider code version, so
    # an edit elsewhere does not commit an identical partition under a new version
    key = stable_hash(file_digest(oracle_path), code_version("clap.partition.oracle"), length=32)
    return write_once(catalog, "partition", partition_from_oracle(oracle_path), key, {"source": "oracle"}, code,
                       {"oracle": file_digest(oracle_path)})


def write_validation_split(catalog: Catalog, partition_version: int, code: str, source: str = "oracle") -> int:
    """The validation split of a partition version's trainval pool, built once for every method."""
    partition = catalog.read_table("partition", version=partition_version).to_pandas()
    partition = partition[partition.source == source]
    samples = catalog.read_table("samples", filter=pads.field("split") == "trainval").to_pandas()
    ingested = catalog.latest_commit_for("samples", {"split": "trainval"})
    if ingested is None:
        raise ClapError(f"no trainval samples in the catalog at {catalog.root}; ingest the trainval split first")
    key = stable_hash(catalog.lineage("partition", partition_version).content_key, partition_version, source,
                      ingested.lineage.content_key, code_version("clap.partition.oracle"), length=32)
    return write_once(catalog, "validation_split", validation_split(partition, samples), key, {}, code,
                       {"partition": partition_version, "samples": catalog.version("samples")})
