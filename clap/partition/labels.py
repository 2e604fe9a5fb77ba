"""A partition from a labeler's segments (the paper's steps 2-4): empirical validation against the frozen
planner (on trainval; the test split's labels do not look at the planner's error unless
``PartitionSettings.validate_test``), spatial coherence per roadblock, one fine label per surviving cluster.

The rows have the oracle partition's columns with the labeler's name as ``source``, so nothing downstream can tell
where a partition came from. Every frame a labeler proposed gets a ``partition_decisions`` row: the step that
made it normal and why, or ``kept`` with its cluster.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Mapping
from dataclasses import dataclass

import pandas as pd
import pyarrow as pa

from clap.errors import ClapError
from clap.partition.coherence import CandidateFrame, coherent_clusters
from clap.partition.settings import PartitionSettings
from clap.partition.validation import Confirmed, FrameDecision, LabeledSegment, validate_route


@dataclass(frozen=True, slots=True)
class LabelPartition:
    partition: pa.Table  # the partition table's columns
    decisions: pa.Table  # the partition_decisions table's columns
    counts: dict[str, int]  # proposed, removed_validation, removed_coherence, challenging, frames


def build_label_partition(routes: pd.DataFrame, segments: pd.DataFrame, ade: Mapping[str, float],
                          xy: Mapping[str, tuple[float, float]], source: str,
                          settings: PartitionSettings) -> LabelPartition:
    """``routes``: route_id, roadblock_id, split, tokens; ``segments``: the labeler's current segments;
    ``ade``: frozen ADE per sample token (a frame without one is not a planner sample and gets no row)."""
    by_route = {rid: g for rid, g in segments.groupby("route_id")} if not segments.empty else {}
    decisions: list[tuple[FrameDecision, str, str, str]] = []  # decision, roadblock, split, route
    candidates: dict[tuple[str, str], list[CandidateFrame]] = defaultdict(list)
    proposed = 0
    for route in routes.itertuples(index=False):
        tokens = list(route.tokens)
        segs = by_route.get(route.route_id)
        if segs is None:
            continue
        labeled = [LabeledSegment(int(s.start_frame), int(s.end_frame),
                                  f"{s.longitudinal}__{s.lateral}__{s.component}__{s.uncertainty}")
                   for s in segs.sort_values("segment_index").itertuples(index=False)]
        proposed += sum(s.end_frame - s.start_frame + 1 for s in labeled)
        if route.split == "test" and not settings.validate_test:
            # held-out labels that do not look at the score: every segment frame that is a planner sample
            segment_frames = [(i, s.fine_label) for s in labeled for i in range(s.start_frame, s.end_frame + 1)]
            confirmed = [Confirmed(tokens[i], label) for i, label in segment_frames if tokens[i] in ade]
            # no planner sample, no partition row: said as validation says it, so every proposed frame has a decision
            decisions += [(FrameDecision(tokens[i], "validation", "no planner prediction for this frame"),
                           route.roadblock_id, route.split, route.route_id) for i, _ in segment_frames
                          if tokens[i] not in ade]
        else:
            confirmed, removed = validate_route(tokens, labeled, ade, settings.delta)
            decisions += [(d, route.roadblock_id, route.split, route.route_id) for d in removed]
        for c in confirmed:
            if c.token not in xy:
                raise ClapError(f"route {route.route_id}: frame {c.token} has no map position in the frames table; "
                                "was the routes table written by another ingestion?")
            x, y = xy[c.token]
            candidates[(route.split, route.roadblock_id)].append(CandidateFrame(c.token, route.route_id, x, y,
                                                                                c.fine_label))
    route_of = {t: r.route_id for r in routes.itertuples(index=False) for t in r.tokens}
    challenging: dict[str, str] = {}
    for (split, rb), frames in sorted(candidates.items()):
        clusters, removed = coherent_clusters(frames, settings)
        decisions += [(d, rb, split, route_of[d.token]) for d in removed]
        for k, cluster in enumerate(clusters):
            for token in cluster.tokens:
                challenging[token] = cluster.fine_label
                decisions.append((FrameDecision(token, "kept", f"cluster {k} of {len(cluster.tokens)} frames, "
                                                f"fine label {cluster.fine_label}"), rb, split, route_of[token]))
    rows = [(t, r.roadblock_id, r.split) for r in routes.itertuples(index=False) for t in r.tokens if t in ade]
    partition = pa.table({
        "token": [t for t, _, _ in rows], "roadblock_id": [rb for _, rb, _ in rows],
        "split": [s for _, _, s in rows], "is_challenging": [t in challenging for t, _, _ in rows],
        "fine_label": [challenging.get(t) for t, _, _ in rows], "source": [source] * len(rows)})
    decision_table = pa.table({
        "token": [d.token for d, *_ in decisions], "roadblock_id": [rb for _, rb, _, _ in decisions],
        "split": [s for _, _, s, _ in decisions], "route_id": [r for *_, r in decisions],
        "source": [source] * len(decisions), "step": [d.step for d, *_ in decisions],
        "reason": [d.reason for d, *_ in decisions]})
    steps = pd.Series([d.step for d, *_ in decisions], dtype=object)
    counts = {"frames": len(rows), "proposed": proposed,
              "removed_validation": int((steps == "validation").sum()),
              "removed_coherence": int((steps == "coherence").sum()), "challenging": len(challenging)}
    return LabelPartition(partition, decision_table, counts)
