"""Per-frame errors folded into the evaluation table's subsets."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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


def subset_rows(roadblock_ids: list[str | None], ade: np.ndarray, fde: np.ndarray, challenging: np.ndarray,
                phase: np.ndarray, applied: np.ndarray | None = None, view: str = "clear") -> list[SubsetRow]:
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
                rows.append(SubsetRow(rb, subset, float(ade[m].mean()), float(fde[m].mean()), int(m.sum()), view))
    return rows
