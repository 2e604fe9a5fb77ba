"""The partition a CLAP run trains from, and the validation split carved from its trainval pool.

Nothing downstream may depend on where a partition came from: here it is built
from the world's oracle labels (source ``oracle``); the labeling pipeline writes
the same columns with its own source.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pyarrow as pa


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
