"""The labeler Protocol and the records every labeler returns."""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

from clap.labeling.cost import Usage
from clap.labeling.routes import RouteInput
from clap.labeling.segments import Segment

# invalid_output: the model answered twice and neither answer was a valid label; invalid_input: the route's own
# files could not be sent (an unreadable image); api_error: the API refused the request (400/403/404/413) or kept
# failing after its retries; budget: not sent, the budget was spent
IssueKind = Literal["invalid_output", "invalid_input", "api_error", "budget"]


@dataclass(frozen=True, slots=True)
class LabelOutcome:
    route_id: str
    request_key: str
    segments: tuple[Segment, ...]  # empty when the route has no decision, and when it has an issue
    issue: str | None = None  # why the route got no labels
    issue_kind: IssueKind | None = None
    # a transient issue (an outage, the budget) says nothing about the route: it is not cached and a rerun sends it
    transient: bool = False
    usage: tuple[Usage, ...] = ()  # one per response (a re-ask adds one)
    batch: bool = False  # answered through the Message Batches API (half price)

    @property
    def labelled(self) -> bool:
        return self.issue is None


class Budget:
    """Dollars a run may spend; shared by concurrent senders, checked before each request is submitted."""

    def __init__(self, limit_usd: float | None) -> None:
        self.limit = limit_usd
        self.spent = 0.0
        self._lock = threading.Lock()

    def exhausted(self) -> bool:
        with self._lock:
            return self.limit is not None and self.spent >= self.limit

    def charge(self, dollars: float) -> None:
        with self._lock:
            self.spent += dollars


class SegmentLabeler(Protocol):
    name: str  # "claude", "kinematic": the partition source its labels become
    model: str  # the model id, or the offline rule's version

    def request_key(self, route: RouteInput) -> str:
        """Equal keys mean an equal request (what is shown, how it is asked): such a route is never sent again."""
        ...

    def label(self, routes: Sequence[RouteInput], budget: Budget,
              on_outcome: Callable[[LabelOutcome], None] | None = None) -> list[LabelOutcome]:
        """One outcome per route, in any order; ``on_outcome`` is called as each arrives (progress, usage)."""
        ...


class BatchStore(Protocol):
    """Where a batch run keeps the ids of the batches it submitted, so a crash between create and poll resumes."""

    def pending(self, run_key: str) -> list[str]:
        """Batch ids submitted under ``run_key`` whose results have not been collected."""
        ...

    def submitted(self, run_key: str, batch_id: str, custom_ids: Sequence[str]) -> None:
        ...

    def collected(self, run_key: str, batch_id: str) -> None:
        ...


class MemoryBatchStore:
    """A BatchStore in memory (tests; a run without a catalog)."""

    def __init__(self) -> None:
        self.batches: dict[str, dict[str, tuple[str, ...]]] = {}
        self.done: set[str] = set()

    def pending(self, run_key: str) -> list[str]:
        return [b for b in self.batches.get(run_key, {}) if b not in self.done]

    def submitted(self, run_key: str, batch_id: str, custom_ids: Sequence[str]) -> None:
        self.batches.setdefault(run_key, {})[batch_id] = tuple(custom_ids)

    def collected(self, run_key: str, batch_id: str) -> None:
        self.done.add(batch_id)
