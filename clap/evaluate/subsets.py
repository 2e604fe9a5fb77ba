"""Per-frame errors and safety sub-scores folded into the evaluation table's subsets."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clap.evaluate.frame_safety import FrameSafety

SUBSETS = ("hard", "normal", "normal_before", "normal_after", "normal_during", "normal_no_event",
           "hard_gated_on", "normal_gated_on")  # the last two: frames a per-frame rule gave the prompts


@dataclass(frozen=True, slots=True)
class SubsetRow:
    roadblock_id: str
    subset: str
    ade: float
    fde: float
    n_frames: int
    view: str = "clear"  # the pixels the frames were seen in (clap.planner.data.ImageView.label)
    # safety over the subset's frames whose whole 4 s scene is annotated (clap.evaluate.frame_safety): how many,
    # the share with an at-fault collision, and each sub-score's mean (None: no frame scored, or no map for dac/pdm)
    n_scored: int = 0
    collision_rate: float | None = None
    nc: float | None = None
    dac: float | None = None
    ep: float | None = None
    ttc: float | None = None
    comfort: float | None = None
    pdm: float | None = None


def subset_rows(roadblock_ids: list[str | None], ade: np.ndarray, fde: np.ndarray, challenging: np.ndarray,
                phase: np.ndarray, applied: np.ndarray | None = None, view: str = "clear",
                safety: FrameSafety | None = None) -> list[SubsetRow]:
    """One row per roadblock and non-empty subset: hard, normal, normal by phase of the drive, and with a
    per-frame rule the hard / normal frames it gave the prompts (their n_frames against hard / normal's is the
    rule's true-positive / false-positive rate)."""
    rows = []
    rbs = np.asarray(roadblock_ids, dtype=object)
    for rb in sorted(set(r for r in roadblock_ids if r is not None)):
        at = rbs == rb
        masks = {"hard": at & challenging, "normal": at & ~challenging}
        for ph in ("before", "after", "during", "no_event"):
            masks[f"normal_{ph}"] = at & ~challenging & (phase == ph)
        gated = applied if applied is not None else np.zeros_like(challenging)
        masks["hard_gated_on"], masks["normal_gated_on"] = at & challenging & gated, at & ~challenging & gated
        for subset in SUBSETS:
            m = masks[subset]
            if m.any():
                extra = safety.subset(m) if safety is not None else {}
                rows.append(SubsetRow(rb, subset, float(ade[m].mean()), float(fde[m].mean()), int(m.sum()), view,
                                      **extra))
    return rows
