"""The labeler partition from the catalog: routes, a labeler's current segments, the frozen planner's ADE and the
frames' map positions in; the ``partition`` rows of that source and its ``partition_decisions`` out."""

from __future__ import annotations

import pyarrow.dataset as pads

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.hashing import stable_hash
from clap.labeling.store import current_requests, current_segments
from clap.labeling.triage import frozen_ade
from clap.partition.commit import write_once
from clap.partition.labels import LabelPartition, build_label_partition
from clap.partition.settings import PartitionSettings
from clap.version import code_version

SPLITS = ("trainval", "test")  # the splits prompts train and are evaluated on (pretrain is the planner's)


def _routes(catalog: Catalog):
    import pandas as pd

    parts = [catalog.read_table("routes", filter=pads.field("split") == s).to_pandas() for s in SPLITS]
    return pd.concat(parts, ignore_index=True)


def _xy(catalog: Catalog) -> dict[str, tuple[float, float]]:
    df = catalog.read_table("frames", filter=pads.field("split").isin(list(SPLITS)),
                            columns=["token", "x", "y"]).to_pandas()
    return {t: (float(x), float(y)) for t, x, y in zip(df.token, df.x, df.y)}


def label_partition_from_catalog(catalog: Catalog, source: str, backbone_hash: str,
                                 settings: PartitionSettings) -> LabelPartition:
    state = current_requests(catalog, source)
    if state.empty:
        raise ClapError(f"labeler {source!r} has labelled no route in the catalog at {catalog.root}; run "
                        f"`clap label --labeler {source}` first")
    return build_label_partition(_routes(catalog), current_segments(catalog, source),
                                 frozen_ade(catalog, backbone_hash, SPLITS), _xy(catalog), source, settings)


def write_label_partition(catalog: Catalog, source: str, backbone_hash: str, settings: PartitionSettings,
                          code: str) -> tuple[int, LabelPartition | None]:
    """The partition version holding ``source``'s rows; an unchanged input commits nothing (and builds nothing)."""
    if source == "oracle":
        raise ClapError("the oracle partition is built from the world's labels (`clap prompts train`), not from a "
                        "labeler; choose --labels claude or kinematic")
    state = current_requests(catalog, source)
    key = stable_hash(source, backbone_hash, settings,
                      sorted(zip(state.route_id, state.request_key, state.outcome)) if not state.empty else [],
                      [catalog.lineage("routes").content_key if catalog.lineage("routes") else None],
                      catalog.version("predictions"), code_version("clap.partition.build"), length=32)
    previous = catalog.latest_commit_for("partition", {"source": source})
    if previous is not None and previous.lineage.content_key == key:
        return previous.version, None
    built = label_partition_from_catalog(catalog, source, backbone_hash, settings)
    inputs = {"segments": catalog.version("segments"), "label_requests": catalog.version("label_requests"),
              "predictions": catalog.version("predictions"), "routes": catalog.version("routes")}
    write_once(catalog, "partition_decisions", built.decisions, key, {"source": source}, code, inputs,
               producer="tasks.partition.build_label_partition")
    version = write_once(catalog, "partition", built.partition, key, {"source": source}, code, inputs,
                         producer="tasks.partition.build_label_partition")
    return version, built
