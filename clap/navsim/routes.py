"""Routes: contiguous traversals of one roadblock in one log, cut to the paper's 6-7 s unit.

Rule (docs/ingestion.md): within one gap-free run, consecutive frames with the
same assigned roadblock form a traversal; frames without a roadblock belong to
none. A traversal of L frames is cut into ceil(L / max_frames) consecutive
pieces whose lengths differ by at most one (30 frames -> 10 + 10 + 10, never
14 + 14 + 2), so no route is a stub too short to show a driving decision.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_ROUTE_FRAMES = 14  # 6-7 s at 2 Hz


@dataclass(frozen=True, slots=True)
class RouteSpan:
    """Frames [start, stop) of a log's kept frames that form one route."""

    roadblock_id: str
    start: int
    stop: int

    def __post_init__(self) -> None:
        if not 0 <= self.start < self.stop:
            raise ValueError(f"empty or negative route span [{self.start}, {self.stop})")


def balanced_pieces(length: int, max_frames: int) -> list[int]:
    """Lengths of ceil(length / max_frames) pieces differing by at most one, longest first."""
    if length <= 0:
        return []
    count = -(-length // max_frames)
    base, extra = divmod(length, count)
    return [base + 1] * extra + [base] * (count - extra)


def route_spans(runs: np.ndarray, roadblock_ids: list[str | None],
                max_frames: int = MAX_ROUTE_FRAMES) -> list[RouteSpan]:
    """Route spans over a log's kept frames, in time order."""
    if max_frames < 1:
        raise ValueError("max_frames must be at least 1")
    spans: list[RouteSpan] = []
    n = len(roadblock_ids)
    i = 0
    while i < n:
        rb = roadblock_ids[i]
        j = i + 1
        while j < n and roadblock_ids[j] == rb and runs[j] == runs[i]:
            j += 1
        if rb is not None:
            start = i
            for size in balanced_pieces(j - i, max_frames):
                spans.append(RouteSpan(rb, start, start + size))
                start += size
        i = j
    return spans
