"""Spatial coherence (the paper's step 3) and fine labels (step 4).

A roadblock's challenging frames should sit at one or a few places of the map: DBSCAN (scikit-learn) clusters the
confirmed frames in map (x, y); isolated frames, small clusters, clusters beyond the few largest, and a route whose
frames in a cluster lie far from the other routes' there are incidental and become normal, each with its reason.
Each surviving cluster gets one fine label, the most frequent of its frames' segment labels.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from clap.partition.settings import PartitionSettings
from clap.partition.validation import FrameDecision


@dataclass(frozen=True, slots=True)
class CandidateFrame:
    token: str
    route_id: str
    x: float
    y: float
    fine_label: str


@dataclass(frozen=True, slots=True)
class Cluster:
    tokens: tuple[str, ...]
    fine_label: str


def coherent_clusters(frames: list[CandidateFrame], settings: PartitionSettings) -> tuple[list[Cluster],
                                                                                            list[FrameDecision]]:
    """One roadblock's (one split's) confirmed frames -> the clusters that survive, and why the rest do not."""
    if not frames:
        return [], []
    from sklearn.cluster import DBSCAN  # imported here: a second's import for a command that may not cluster

    xy = np.array([(f.x, f.y) for f in frames])
    labels = DBSCAN(eps=settings.eps_m, min_samples=settings.min_samples).fit_predict(xy)
    removed: list[FrameDecision] = []
    groups: list[list[int]] = []
    for i in np.flatnonzero(labels == -1):
        removed.append(FrameDecision(frames[i].token, "coherence",
                                     f"isolated: fewer than {settings.min_samples} confirmed frames within "
                                     f"{settings.eps_m:g} m"))
    for c in sorted(set(labels) - {-1}):
        members = [int(i) for i in np.flatnonzero(labels == c)]
        members, far = _close_routes(frames, members, xy, settings)
        removed += far
        if len(members) < settings.min_cluster_frames:
            removed += [FrameDecision(frames[i].token, "coherence",
                                      f"a cluster of {len(members)} frames, fewer than "
                                      f"{settings.min_cluster_frames}") for i in members]
            continue
        groups.append(members)
    groups.sort(key=lambda g: (-len(g), frames[g[0]].token))
    for g in groups[settings.max_clusters:]:
        removed += [FrameDecision(frames[i].token, "coherence",
                                  f"a cluster of {len(g)} frames, smaller than the roadblock's "
                                  f"{settings.max_clusters} largest") for i in g]
    clusters = []
    for g in groups[:settings.max_clusters]:
        votes = Counter(frames[i].fine_label for i in g)
        label = sorted(votes.items(), key=lambda kv: (-kv[1], kv[0]))[0][0]
        clusters.append(Cluster(tuple(frames[i].token for i in g), label))
    return clusters, removed


def _close_routes(frames: list[CandidateFrame], members: list[int], xy: np.ndarray,
                  settings: PartitionSettings) -> tuple[list[int], list[FrameDecision]]:
    """Drop the frames of a route whose centroid in the cluster lies far from every other route's."""
    routes = sorted({frames[i].route_id for i in members})
    if len(routes) < 2:
        return members, []
    centroid = {r: xy[[i for i in members if frames[i].route_id == r]].mean(axis=0) for r in routes}
    keep, removed = [], []
    for r in routes:
        others = [np.hypot(*(centroid[r] - centroid[o])) for o in routes if o != r]
        nearest = float(min(others))
        rows = [i for i in members if frames[i].route_id == r]
        if nearest > settings.max_route_offset_m:
            removed += [FrameDecision(frames[i].token, "coherence",
                                      f"its route's frames in this cluster lie {nearest:.0f} m from the nearest "
                                      f"other route's (more than {settings.max_route_offset_m:g} m)") for i in rows]
        else:
            keep += rows
    return sorted(keep), removed
