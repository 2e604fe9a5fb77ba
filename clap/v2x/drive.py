"""A vehicle's replay of a split: its own logs read by ingestion's reader, each frame's roadblock looked up from its
pose, the roadblock's pair fetched on entering it (revalidated by ETag), applied to the frozen planner, and every
frame predicted. The per-frame table it writes is what proves the loop: its ADE on a roadblock's test frames is the
evaluation's for the pair the registry names (the vehicle-drive test in tests/flows/test_flow_demo.py).

The inputs are built from the logs with ``clap.planner.data.planner_data``, the function the catalog's loader uses,
so the planner sees on the vehicle what it saw when the pair was scored.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from clap.errors import ClapError
from clap.evaluate.predict import predict_frames
from clap.navsim.discover import log_paths
from clap.navsim.ingest import ingest_log
from clap.navsim.roadblocks import make_strategy
from clap.navsim.settings import IngestSettings
from clap.planner.backbone import Backbone
from clap.planner.data import CAMERA_COLUMNS, planner_data
from clap.progress import progress
from clap.prompting.prompt_set import prompts_from_bytes
from clap.v2x.client import V2XClient


@dataclass(frozen=True, slots=True)
class DriveSummary:
    frames: int
    with_pair: int  # frames a fetched pair drove
    fetches: int  # roadblock entries (each one a fetch or a revalidation)
    revalidated: int  # ... answered 304
    bare: dict[str, int]  # frames the bare planner drove, by reason


def _log_samples(path: Path, world: Path, split: str) -> tuple[pd.DataFrame, pd.DataFrame]:
    """One log's samples and frames as ingestion derives them (no roadblock map: the vehicle asks the service)."""
    tables = ingest_log(path, world, IngestSettings(split=split), make_strategy("navsim-route"))
    return tables.samples.to_pandas(), tables.frames.to_pandas().set_index("token")


def drive_split(world: str | Path, split: str, client: V2XClient, model: Backbone,
                show_progress: bool | None = None) -> tuple[pd.DataFrame, DriveSummary]:
    """Per frame (token, log, roadblock, what drove it, ADE, FDE, the trajectory) and the drive's summary."""
    world = Path(world)
    rows, fetches, revalidated = [], 0, 0
    paths = log_paths(world, split)
    with progress(f"drive {split}", len(paths), show_progress) as advance:
        for path in paths:
            samples, frames = _log_samples(path, world, split)
            if samples.empty:
                advance()
                continue
            samples = samples.sort_values("timestamp_us").reset_index(drop=True)
            pose = frames.loc[samples.token, ["x", "y", "heading"]].to_numpy(np.float64)
            samples["roadblock_id"] = [client.lookup(x, y, h) for x, y, h in pose]
            cams = frames.loc[samples.token]
            images = pd.DataFrame({c: [str(Path(r) / p) for r, p in zip(cams.sensor_root, cams[c])]
                                   for c in CAMERA_COLUMNS}, index=cams.index)
            data = planner_data(samples, frames, images, model.cameras, show_progress=False)
            # a vehicle fetches on entering a roadblock: one fetch per run of frames in the same one
            runs = np.flatnonzero(np.r_[True, np.array(data.roadblock_ids[1:], dtype=object)
                                        != np.array(data.roadblock_ids[:-1], dtype=object)])
            for start, stop in zip(runs, np.r_[runs[1:], len(data)]):
                roadblock = data.roadblock_ids[start]
                part = data.subset(range(start, stop))
                pair, reason = None, "off-map"
                if roadblock is not None:
                    outcome = client.fetch(roadblock)
                    fetches += 1
                    pair, reason = outcome.pair, outcome.reason
                    revalidated += bool(pair is not None and pair.revalidated)
                pset = prompts_from_bytes(pair.data, pair.method) if pair is not None else None
                pred = predict_frames(model, part, pset, pair.layer if pair is not None else 0)
                for k, token in enumerate(part.tokens):
                    rows.append({"token": token, "log_name": path.stem, "roadblock_id": roadblock,
                                 "drove": pair.method if pair is not None else "frozen",
                                 "etag": pair.etag if pair is not None else None, "bare_reason": reason or None,
                                 "ade": float(pred.ade[k]), "fde": float(pred.fde[k]),
                                 "trajectory": pred.trajectory[k].astype(np.float64).ravel().tolist()})
            advance()
    if not rows:
        raise ClapError(f"no sample frames in split {split!r} of {world}: nothing to drive")
    table = pd.DataFrame(rows)
    bare = table[table.etag.isna()].bare_reason.fillna("frozen").value_counts().to_dict()
    return table, DriveSummary(len(table), int(table.etag.notna().sum()), fetches, revalidated,
                               {str(k): int(v) for k, v in bare.items()})
