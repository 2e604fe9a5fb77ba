"""The labeler partition from the catalog: routes, a labeler's current segments, the frozen planner's ADE and the
frames' map positions in; the ``partition`` rows of that source and its ``partition_decisions`` out."""

from __future__ import annotations

import pandas as pd
import pyarrow.dataset as pads

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.hashing import stable_hash
from clap.labeling.store import current_requests, current_segments
from clap.labeling.triage import frozen_ade
from clap.partition.write_once import write_once
from clap.partition.labels import LabelPartition, build_label_partition
from clap.partition.settings import PartitionSettings
from clap.version import code_version

SPLITS = ("trainval", "test")  # the splits prompts train and are evaluated on (pretrain is the planner's)
# routes in these states have labels a partition can read: a labelled route's segments, a triaged route's none
# (lossless: validation could not have kept a segment of it); any other route has no rows
LABELLED = ("labelled", "triaged")


def _routes(catalog: Catalog) -> pd.DataFrame:
    parts = [catalog.read_table("routes", filter=pads.field("split") == s).to_pandas() for s in SPLITS]
    return pd.concat(parts, ignore_index=True)


def _xy(catalog: Catalog) -> dict[str, tuple[float, float]]:
    df = catalog.read_table("frames", filter=pads.field("split").isin(list(SPLITS)),
                            columns=["token", "x", "y"]).to_pandas()
    return {t: (float(x), float(y)) for t, x, y in zip(df.token, df.x, df.y)}


def _split_content(catalog: Catalog, table: str) -> list[str | None]:
    """The content keys of ``table``'s trainval and test partitions: what the partition's rows depend on."""
    out = []
    for split in SPLITS:
        commit = catalog.latest_commit_for(table, {"split": split})
        out.append(commit.lineage.content_key or f"{table}@{commit.version}" if commit and commit.lineage else None)
    return out


def _check_triage(state: pd.DataFrame, source: str, backbone_hash: str, settings: PartitionSettings) -> None:
    """Triage is lossless only for the delta and planner it used: a smaller delta or another planner could keep a
    segment of a route that was never sent."""
    triaged = state[state.outcome == "triaged"]
    if triaged.empty:
        return
    if not settings.validate_test and "split" in triaged and (triaged.split == "test").any():
        n = int((triaged.split == "test").sum())
        raise ClapError(f"{n} test routes of labeler {source!r} were triaged (left unsent for a low frozen-planner "
                        "error), so their labels would look at the score the test split judges methods by; run "
                        f"`clap label --labeler {source}` again (it sends them now) or build with validate_test")
    looser = triaged[triaged.triage_delta.astype(float) > settings.delta + 1e-12]
    if not looser.empty:
        raise ClapError(f"{len(looser)} routes of labeler {source!r} were triaged with delta "
                        f"{looser.triage_delta.max():g} m, more than this partition's {settings.delta:g} m: they "
                        f"could hold segments it would keep; label again with the same delta "
                        f"(`clap label --labeler {source}` after setting triage_delta) or build with --delta "
                        f"{looser.triage_delta.max():g}")
    other = triaged[triaged.backbone_hash != backbone_hash]
    if not other.empty:
        raise ClapError(f"{len(other)} routes of labeler {source!r} were triaged with planner "
                        f"{other.backbone_hash.iloc[0]}, not {backbone_hash}; run `clap label --labeler {source} "
                        f"--planner {backbone_hash}` first")


def label_partition_from_catalog(catalog: Catalog, source: str, backbone_hash: str,
                                 settings: PartitionSettings) -> LabelPartition:
    state = current_requests(catalog, source)
    if state.empty:
        raise ClapError(f"labeler {source!r} has labelled no route in the catalog at {catalog.root}; run "
                        f"`clap label --labeler {source}` first")
    _check_triage(state, source, backbone_hash, settings)
    routes = _routes(catalog)
    usable = set(state.route_id[state.outcome.isin(LABELLED)])
    built = build_label_partition(routes[routes.route_id.isin(usable)], current_segments(catalog, source),
                                  frozen_ade(catalog, backbone_hash, SPLITS), _xy(catalog), source, settings)
    built.counts["unlabelled_routes"] = int((~routes.route_id.isin(usable)).sum())
    return built


def write_label_partition(catalog: Catalog, source: str, backbone_hash: str, settings: PartitionSettings,
                          code: str) -> tuple[int, LabelPartition | None]:
    """The partition version holding ``source``'s rows; an unchanged input commits nothing (and builds nothing)."""
    if source == "oracle":
        raise ClapError("the oracle partition is built from the world's labels (`clap prompts train`), not from a "
                        "labeler; choose --labels claude or kinematic")
    state = current_requests(catalog, source)
    pred = [catalog.latest_commit_for("predictions", {"split": s}) for s in SPLITS]
    key = stable_hash(source, backbone_hash, settings,
                      sorted(zip(state.route_id, state.request_key, state.outcome)) if not state.empty else [],
                      _split_content(catalog, "routes"), _split_content(catalog, "frames"),
                      [c.version if c is not None else None for c in pred],
                      code_version("clap.partition.build"), length=32)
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
