"""Settings of the partition built from labels: empirical validation's delta and the spatial-coherence clustering."""

from __future__ import annotations

from dataclasses import dataclass

from clap.errors import ClapError


@dataclass(frozen=True, slots=True)
class PartitionSettings:
    delta: float = 0.5  # metres: keep a segment iff its mean ADE > its route's mean ADE + delta (the paper's 0.5 m)
    # DBSCAN over a roadblock's confirmed frames in map (x, y): frames 0.5 s apart at 8-12 m/s lie 4-6 m apart,
    # so a radius of 7 m chains one traversal's consecutive frames and a stray frame stays alone
    eps_m: float = 7.0
    min_samples: int = 2
    min_cluster_frames: int = 3  # smaller clusters are incidental
    max_clusters: int = 3  # "one or a few" clusters per roadblock: the largest are kept
    # a route whose frames in a cluster lie farther than this from the other routes' frames there is incidental
    max_route_offset_m: float = 25.0
    # The paper validates every split's segments against the frozen planner's ADE. On the test split that picks
    # hard frames for the frozen planner's high error on those very frames, and any other planner then scores
    # better there on average (regression to the mean; docs/evaluation.md measures it). False: the test split's
    # labels are the labeler's segments and spatial coherence alone. Test routes are never triaged, whatever this
    # says (clap.labeling.triage.TRIAGED_SPLITS): True brings back validation, for comparison, not triage.
    validate_test: bool = False

    def __post_init__(self) -> None:
        if self.delta < 0:
            raise ClapError(f"--delta must be >= 0 metres, not {self.delta}")
        if self.eps_m <= 0 or self.min_samples < 1 or self.min_cluster_frames < 1 or self.max_clusters < 1:
            raise ClapError(f"partition settings: eps_m > 0, min_samples >= 1, min_cluster_frames >= 1 and "
                            f"max_clusters >= 1 are required, not {self.eps_m}, {self.min_samples}, "
                            f"{self.min_cluster_frames} and {self.max_clusters}")
