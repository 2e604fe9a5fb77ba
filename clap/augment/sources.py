"""The frames an augmentation run edits, with every field they inherit: the frame, its sample, its partition label.

Only planner samples are edited (a frame without a full trajectory window trains and evaluates nothing), and only
those of the roadblocks asked for.
"""

from __future__ import annotations

import pandas as pd
import pyarrow.dataset as pads

from clap.augment.settings import EDITED_CAMERAS
from clap.catalog import Catalog
from clap.errors import ClapError
from clap.partition.frames import ingested_only

FRAME_FIELDS = ("token", "log_name", "split", "scene_token", "timestamp_us", "x", "y", "heading", "vx", "vy", "ax",
                "ay", "driving_command", "roadblock_id", "sensor_root", *EDITED_CAMERAS)
SAMPLE_FIELDS = ("token", "route_id", "history", "future")
LABEL_FIELDS = ("partition_source", "is_challenging", "fine_label")


def partition_labels(catalog: Catalog, source: str | None, version: int | None = None) -> pd.DataFrame:
    """token -> (partition_source, is_challenging, fine_label) of one partition source; empty without one."""
    empty = pd.DataFrame(columns=["token", *LABEL_FIELDS])
    if source is None or catalog.version("partition") is None:
        return empty
    part = catalog.read_table("partition", version=version, filter=pads.field("source") == source,
                              columns=["token", "is_challenging", "fine_label"]).to_pandas()
    if part.empty:
        return empty
    return part.assign(partition_source=source)[["token", *LABEL_FIELDS]]


def edit_sources(catalog: Catalog, split: str, roadblock_ids: list[str] | None, labels: str | None,
                 partition_version: int | None = None) -> pd.DataFrame:
    """One row per sample of ``split`` in ``roadblock_ids`` (all roadblocks when None), time-ordered per log, with
    the frame's, sample's and (when ``labels`` names a partition source) label fields."""
    flt = pads.field("split") == split
    frames = catalog.read_table("frames", filter=flt, columns=list(FRAME_FIELDS)).to_pandas()
    samples = catalog.read_table("samples", filter=flt, columns=list(SAMPLE_FIELDS)).to_pandas()
    df = frames.merge(samples, on="token", how="inner")
    if roadblock_ids is not None:
        df = df[df.roadblock_id.isin(roadblock_ids)]
    else:
        df = df[df.roadblock_id.notna()]
    if df.empty:
        which = f"roadblocks {', '.join(roadblock_ids[:3])}" if roadblock_ids else "any roadblock"
        raise ClapError(f"no {split} samples of {which} in the catalog at {catalog.root}; ingest them first")
    df = df.merge(partition_labels(catalog, labels, partition_version), on="token", how="left")
    return df.sort_values(["log_name", "timestamp_us"]).reset_index(drop=True)


def roadblocks_with_labels(catalog: Catalog, source: str, split: str, version: int | None = None) -> list[str]:
    """The roadblocks a partition source labels in ``split``: the ones prompt training and evaluation read."""
    if catalog.version("partition") is None:
        raise ClapError(f"no partition in the catalog at {catalog.root}; build one first or name --roadblocks")
    part = catalog.read_table("partition", version=version,
                              filter=(pads.field("source") == source) & (pads.field("split") == split),
                              columns=["token", "roadblock_id"]).to_pandas()
    # an oracle labels its whole world; the catalog may hold only some of its logs: edit what was ingested
    return sorted(ingested_only(catalog, part).roadblock_id.unique())
