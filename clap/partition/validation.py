"""Empirical validation (the paper's step 2): a labeled segment counts only where the frozen planner does fail.

Keep a segment iff mean ADE(segment) > mean ADE(route) + delta; inside a kept segment, a frame whose ADE is below
the route's mean is normal. Frames without a prediction have no ADE and count for neither mean.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from clap.labeling.triage import route_ades


@dataclass(frozen=True, slots=True)
class LabeledSegment:
    start_frame: int
    end_frame: int
    fine_label: str


@dataclass(frozen=True, slots=True)
class FrameDecision:
    token: str
    step: str  # validation, coherence, kept
    reason: str


@dataclass(frozen=True, slots=True)
class Confirmed:
    token: str
    fine_label: str


def validate_route(tokens: Sequence[str], segments: Sequence[LabeledSegment], ade: Mapping[str, float],
                   delta: float) -> tuple[list[Confirmed], list[FrameDecision]]:
    """The route's confirmed challenging frames, and a decision for each segment frame validation removed."""
    values = route_ades(tokens, ade)
    known = ~np.isnan(values)
    confirmed: list[Confirmed] = []
    removed: list[FrameDecision] = []
    if not known.any():
        return confirmed, [FrameDecision(tokens[i], "validation", "no planner prediction for any frame of the route")
                           for s in segments for i in range(s.start_frame, s.end_frame + 1)]
    mean = float(values[known].mean())
    for k, s in enumerate(segments):
        idx = np.arange(s.start_frame, s.end_frame + 1)
        seg = values[idx][known[idx]]
        seg_mean = float(seg.mean()) if seg.size else float("nan")
        if not seg.size or seg_mean <= mean + delta:
            why = (f"segment {k} ({s.fine_label}): mean ADE {seg_mean:.2f} m is not above the route mean "
                   f"{mean:.2f} m + delta {delta:g} m") if seg.size else f"segment {k}: no frame has a prediction"
            removed += [FrameDecision(tokens[i], "validation", why) for i in idx]
            continue
        for i in idx:
            if not known[i]:
                removed.append(FrameDecision(tokens[i], "validation", "no planner prediction for this frame"))
            elif values[i] < mean:
                removed.append(FrameDecision(tokens[i], "validation",
                                             f"in kept segment {k}, but its ADE {values[i]:.2f} m is below the "
                                             f"route mean {mean:.2f} m"))
            else:
                confirmed.append(Confirmed(tokens[i], s.fine_label))
    return confirmed, removed
