"""The labeler Protocol and the records every labeler returns."""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Literal, Protocol

from clap.errors import ClapError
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
    # the answer's entry in the sync journal (clap.labeling.journal), "" when it was not journaled: each table's
    # commit records the ids it wrote, so an answer recovered after a kill is committed once
    answer_id: str = ""

    @property
    def labelled(self) -> bool:
        return self.issue is None


class Budget:
    """Dollars a run may spend; shared by concurrent senders. Two ways to spend it:

    - sync: ``exhausted()`` before each request, ``charge()`` its real cost when it is answered. Requests already
      in flight when the limit is crossed still cost: the overshoot is below ``max_concurrency`` times the largest
      request's cost.
    - batch: ``reserve()`` a request's estimated cost before it joins a batch (refused when the reservations and
      the spend would pass the limit), then ``settle()`` the reservation on the real cost when its result arrives,
      or ``release()`` it when the request was not billed. A batch's requests are all in flight at once, so only
      reservations keep it under the limit.
    """

    def __init__(self, limit_usd: float | None) -> None:
        if limit_usd is not None and limit_usd < 0:
            raise ClapError(f"a budget must be >= 0 dollars, not {limit_usd}")
        self.limit = limit_usd
        self.spent = 0.0
        self.reserved = 0.0
        self._lock = threading.Lock()

    def exhausted(self) -> bool:
        with self._lock:
            return self.limit is not None and self.spent + self.reserved >= self.limit

    def charge(self, dollars: float) -> None:
        with self._lock:
            self.spent += dollars

    def reserve(self, dollars: float) -> bool:
        """Hold ``dollars`` for a request about to be submitted; False (nothing held) when it would pass the limit."""
        with self._lock:
            if self.limit is not None and self.spent + self.reserved + dollars > self.limit:
                return False
            self.reserved += dollars
            return True

    def settle(self, reserved: float, dollars: float) -> None:
        """A reserved request was answered: its reservation becomes its real cost."""
        with self._lock:
            self.reserved = max(0.0, self.reserved - reserved)
            self.spent += dollars

    def release(self, reserved: float) -> None:
        """A reserved request was not billed (not submitted, errored, expired, canceled)."""
        with self._lock:
            self.reserved = max(0.0, self.reserved - reserved)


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


@dataclass(frozen=True, slots=True)
class BatchIntent:
    """A batch about to be created, recorded before ``batches.create`` is sent: a run killed after the API made the
    batch and before its id was recorded finds it again through ``batches.list`` instead of paying twice."""

    intent_id: str
    custom_ids: tuple[str, ...]  # the requests it holds, in order
    at: datetime  # UTC, when it was recorded: the batch's created_at comes after it, give or take clock skew

    def __post_init__(self) -> None:
        if self.at.tzinfo is None:
            raise ClapError(f"batch intent {self.intent_id}: its time {self.at} has no time zone; expected UTC")
        if not self.custom_ids:
            raise ClapError(f"batch intent {self.intent_id} holds no request")


class BatchStore(Protocol):
    """Where a batch run keeps what it submitted, so a crash anywhere between create and commit resumes.

    The order of one create: ``intend`` (durable), ``batches.create``, ``submitted`` with the id it returned; a
    create the API answered with an error is ``void``. ``collected`` follows once the batch's results are read.
    """

    def pending(self, run_key: str) -> list[str]:
        """Batch ids submitted under ``run_key`` whose results have not been collected."""
        ...

    def intend(self, run_key: str, intent: BatchIntent) -> None:
        ...

    def open_intents(self, run_key: str) -> list[BatchIntent]:
        """Intents of ``run_key`` with neither a batch id nor a void mark: their create may have made a batch."""
        ...

    def known_batches(self) -> set[str]:
        """Every batch id recorded under any run key (an adopted batch must be no other run's)."""
        ...

    def submitted(self, run_key: str, batch_id: str, custom_ids: Sequence[str], intent_id: str | None = None) -> None:
        ...

    def void(self, run_key: str, intent_id: str) -> None:
        """The intent made no batch (the API refused the create, or no batch of it was found)."""
        ...

    def collected(self, run_key: str, batch_id: str) -> None:
        ...


class MemoryBatchStore:
    """A BatchStore in memory (tests; a run without a catalog)."""

    def __init__(self) -> None:
        self.batches: dict[str, dict[str, tuple[str, ...]]] = {}
        self.intents: dict[str, dict[str, BatchIntent]] = {}
        self.resolved: set[str] = set()  # intent ids with a batch id or a void mark
        self.done: set[str] = set()

    def pending(self, run_key: str) -> list[str]:
        return [b for b in self.batches.get(run_key, {}) if b not in self.done]

    def intend(self, run_key: str, intent: BatchIntent) -> None:
        self.intents.setdefault(run_key, {})[intent.intent_id] = intent

    def open_intents(self, run_key: str) -> list[BatchIntent]:
        return [i for k, i in self.intents.get(run_key, {}).items() if k not in self.resolved]

    def known_batches(self) -> set[str]:
        return {b for batches in self.batches.values() for b in batches}

    def submitted(self, run_key: str, batch_id: str, custom_ids: Sequence[str], intent_id: str | None = None) -> None:
        self.batches.setdefault(run_key, {})[batch_id] = tuple(custom_ids)
        if intent_id is not None:
            self.resolved.add(intent_id)

    def void(self, run_key: str, intent_id: str) -> None:
        self.resolved.add(intent_id)

    def collected(self, run_key: str, batch_id: str) -> None:
        self.done.add(batch_id)
