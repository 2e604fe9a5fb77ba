"""Claude as a segment labeler through the Message Batches API: the same requests as the sync path at half price,
answered within 24 hours.

One run, as a recipe:

1. the run key: a hash of the routes' request keys; the store's batches still pending under it are collected first
   (a run that crashed between create and poll resumes instead of paying twice);
2. every route not answered by them becomes one batch request, ``custom_id`` derived from its request key; requests
   are packed into batches under ``batch_max_bytes`` (their JSON as the SDK sends it) and ``batch_max_requests``;
3. each batch id is recorded in the store as soon as it is created, before any poll;
4. batches are polled every ``batch_poll_s`` until ``processing_status == "ended"``, then their results (in any
   order) are joined on ``custom_id`` and validated like the sync path's answers;
5. what needs another round goes into the next batches: an invalid answer is re-asked once with its conversation,
   a transiently errored, expired or canceled request is resubmitted, at most ``max_resubmits`` times per route;
   non-transient errors become ``api_error`` issues. Steps 2-5 repeat until no request is left.

The budget is checked before each request joins a batch, but a batch is priced only when its results arrive: a
round can spend past the limit by up to its own cost.
"""

from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import anthropic

from clap.errors import ClapError, InputFormatError
from clap.hashing import stable_hash
from clap.labeling.base import BatchStore, Budget, LabelOutcome, MemoryBatchStore
from clap.labeling.claude import (budget_outcome, client_from_environment, credentials_rejected, describe_api_error,
                                  reask_turns, response_usage, validate_message)
from clap.labeling.cost import Usage, prices_for
from clap.labeling.request import Prompt, request_key, request_params
from clap.labeling.routes import RouteInput
from clap.labeling.segments import LabelValidationError
from clap.labeling.settings import LabelSettings

log = logging.getLogger(__name__)

# the API's rule for a request's custom_id (Message Batches reference)
CUSTOM_ID_RE = re.compile(r"^[a-zA-Z0-9_-]{1,64}$")
# the error types of an errored batch result that say nothing about the request: resubmitted in the next batch
TRANSIENT_ERROR_TYPES = frozenset({"overloaded_error", "api_error", "rate_limit_error", "timeout_error"})
_REQUESTS_ENVELOPE = len(b'{"requests":[]}')


def custom_id_for(key: str, reask: bool = False) -> str:
    """``clap-{request key}-a`` for the first ask, ``-r`` for the re-ask: unique within a batch, since a route
    is in a batch once, and the suffix says on a resume whether an answer was already the second one."""
    cid = f"clap-{key}-{'r' if reask else 'a'}"
    if not CUSTOM_ID_RE.match(cid):
        raise ClapError(f"request key {key!r} makes custom_id {cid!r}, which breaks the API's rule "
                        "(1-64 characters of a-z, A-Z, 0-9, _ and -)")
    return cid


def parse_custom_id(cid: str) -> tuple[str, bool] | None:
    """(request key, re-ask) of a custom_id this module made; None for any other."""
    m = re.fullmatch(r"clap-([a-zA-Z0-9_-]+)-([ar])", cid)
    return (m.group(1), m.group(2) == "r") if m else None


def run_key_for(keys: Iterable[str]) -> str:
    """The same set of request keys gives the same run key, in any order."""
    return stable_hash("claude-batch", sorted(set(keys)), length=32)


def request_bytes(request: dict) -> int:
    """A batch request's size as the SDK serialises it (compact JSON, UTF-8), plus the comma that joins it."""
    return len(json.dumps(request, ensure_ascii=False, separators=(",", ":"), allow_nan=False).encode()) + 1


@dataclass(slots=True, eq=False)
class _Route:
    """One route's progress across batches (internal, mutable)."""

    route: RouteInput
    key: str
    history: list[dict] = field(default_factory=list)  # the re-ask's turns; empty for the first ask
    usage: list[Usage] = field(default_factory=list)
    resubmits: int = 0
    first_error: str | None = None  # the validation error the re-ask answers

    @property
    def reask(self) -> bool:
        return bool(self.history)


class BatchLabeler:
    """SegmentLabeler over ``client.messages.batches`` (name "claude", priced at the batch discount).

    ``client``: as ClaudeLabeler's. ``store``: where batch ids wait for collection (default: in memory, which
    resumes nothing across processes). ``sleep``: between polls (tests inject one). ``max_resubmits``: how many
    times one route's request is resubmitted after a transient error, an expiry or a cancellation.
    """

    name = "claude"

    def __init__(self, settings: LabelSettings, prompt: Prompt, client: anthropic.Anthropic | None = None,
                 store: BatchStore | None = None, sleep: Callable[[float], None] = time.sleep,
                 max_resubmits: int = 2) -> None:
        prices_for(settings.model)
        if max_resubmits < 0:
            raise ClapError(f"max_resubmits must be >= 0, not {max_resubmits}")
        self.settings = settings
        self.prompt = prompt
        self.model = settings.model
        self.client = client if client is not None else client_from_environment(settings)
        self.store: BatchStore = store if store is not None else MemoryBatchStore()
        self.sleep = sleep
        self.max_resubmits = max_resubmits

    def request_key(self, route: RouteInput) -> str:
        return request_key(route, self.settings, self.prompt)

    def run_key(self, routes: Sequence[RouteInput]) -> str:
        return run_key_for(self.request_key(r) for r in routes)

    def label(self, routes: Sequence[RouteInput], budget: Budget,
              on_outcome: Callable[[LabelOutcome], None] | None = None,
              store: BatchStore | None = None, run_key: str | None = None) -> list[LabelOutcome]:
        """One outcome per route; ``on_outcome`` is called as each batch's results are read. ``store``: this run's
        batch store, in place of the constructor's. ``run_key``: the key of an earlier run to finish (default: the
        key of these routes), so a run whose routes were partly committed meanwhile still finds its batches.

        Raises CredentialsRejected on a 401, and ClapError when a submitted batch cannot be polled or read (its id
        stays in the store: a rerun with the same routes collects it).
        """
        store = store if store is not None else self.store
        state: dict[str, _Route] = {}
        for route in routes:
            key = self.request_key(route)
            if key in state:
                raise ClapError(f"route {route.route_id} is given twice (request key {key}); a batch holds a "
                                "request once")
            state[key] = _Route(route, key)
        run_key = run_key or run_key_for(state)
        done: dict[str, LabelOutcome] = {}

        def emit(outcome: LabelOutcome) -> None:
            done[outcome.request_key] = outcome
            if on_outcome is not None:
                on_outcome(outcome)

        queue: dict[str, _Route] = {}
        pending = store.pending(run_key)
        if pending:
            log.info("collecting %d batch(es) a previous run submitted under run key %s", len(pending), run_key)
            # a resumed batch's membership is not known: any of this run's custom ids may answer in it
            lookup = {custom_id_for(k, reask): item for k, item in state.items() for reask in (False, True)}
            queue = self._collect(store, run_key, pending, lookup, budget, emit, done, expect_all=False)
        queue.update({k: item for k, item in state.items() if k not in done and k not in queue})

        while queue:
            submitted, in_flight = self._submit(store, run_key, list(queue.values()), budget, emit)
            if not submitted:
                break
            queue = self._collect(store, run_key, submitted, in_flight, budget, emit, done, expect_all=True)
        return [done[k] for k in state if k in done]

    # -- submit ----------------------------------------------------------------------------------------------------

    def _submit(self, store: BatchStore, run_key: str, items: list[_Route], budget: Budget,
                emit: Callable[[LabelOutcome], None]) -> tuple[list[str], dict[str, _Route]]:
        """Create the batches of one round; (batch ids, custom_id -> route) of what was submitted."""
        s = self.settings
        batch_ids: list[str] = []
        in_flight: dict[str, _Route] = {}
        chunk: list[tuple[str, _Route, dict]] = []
        chunk_bytes = _REQUESTS_ENVELOPE

        def flush() -> None:
            nonlocal chunk, chunk_bytes
            if chunk:
                batch_id = self._create(store, run_key, chunk, emit)
                if batch_id is not None:
                    batch_ids.append(batch_id)
                    in_flight.update({cid: item for cid, item, _ in chunk})
            chunk, chunk_bytes = [], _REQUESTS_ENVELOPE

        for item in items:
            if budget.exhausted():
                emit(budget_outcome(item.route, item.key, budget, item.usage, reask=item.reask, batch=True))
                continue
            cid = custom_id_for(item.key, item.reask)
            try:
                params = request_params(item.route, s, self.prompt, item.history)
            except InputFormatError as exc:  # this route's image: its issue, the others go on
                emit(LabelOutcome(item.route.route_id, item.key, (), issue=str(exc), issue_kind="invalid_input",
                                  usage=tuple(item.usage), batch=True))
                continue
            params["temperature"] = s.temperature  # a batch request's params take it directly
            request = {"custom_id": cid, "params": params}
            size = request_bytes(request)
            if size + _REQUESTS_ENVELOPE > s.batch_max_bytes:
                emit(LabelOutcome(item.route.route_id, item.key, (), issue=f"the request is {size} bytes, more than "
                                  f"batch_max_bytes ({s.batch_max_bytes}) allows one batch", issue_kind="api_error",
                                  usage=tuple(item.usage), batch=True))
                continue
            if chunk and (chunk_bytes + size > s.batch_max_bytes or len(chunk) >= s.batch_max_requests):
                flush()
            chunk.append((cid, item, request))
            chunk_bytes += size
        flush()
        return batch_ids, in_flight

    def _create(self, store: BatchStore, run_key: str, chunk: list[tuple[str, _Route, dict]],
                emit: Callable[[LabelOutcome], None]) -> str | None:
        try:
            batch = self.client.messages.batches.create(requests=[request for _, _, request in chunk])
        except anthropic.AuthenticationError as exc:
            raise credentials_rejected(exc) from None
        except anthropic.APIError as exc:
            reason, transient = describe_api_error(exc, self.client.max_retries)
            for _, item, _ in chunk:
                emit(LabelOutcome(item.route.route_id, item.key, (), issue=f"batch not created: {reason}",
                                  issue_kind="api_error", transient=transient, usage=tuple(item.usage), batch=True))
            return None
        # recorded before the first poll: from here on a crash resumes this batch instead of paying for it again
        store.submitted(run_key, batch.id, [cid for cid, _, _ in chunk])
        log.info("submitted batch %s with %d request(s)", batch.id, len(chunk))
        return batch.id

    # -- collect ---------------------------------------------------------------------------------------------------

    def _collect(self, store: BatchStore, run_key: str, batch_ids: list[str], in_flight: dict[str, _Route],
                 budget: Budget, emit: Callable[[LabelOutcome], None], done: dict[str, LabelOutcome],
                 expect_all: bool) -> dict[str, _Route]:
        """Poll until every batch ended and read its results; the routes that need another round."""
        again: dict[str, _Route] = {}
        answered: set[str] = set()
        waiting = list(batch_ids)
        while waiting:
            still = []
            for batch_id in waiting:
                try:
                    batch = self.client.messages.batches.retrieve(batch_id)
                except anthropic.NotFoundError:
                    # deleted, or another workspace's: nothing to collect; its routes are sent again
                    log.warning("batch %s no longer exists; its requests are sent again", batch_id)
                    store.collected(run_key, batch_id)
                    continue
                except anthropic.APIError as exc:
                    raise self._poll_error(batch_id, exc) from None
                if batch.processing_status != "ended":
                    still.append(batch_id)
                    continue
                self._read(batch_id, in_flight, budget, emit, done, again, answered)
                store.collected(run_key, batch_id)
            waiting = still
            if waiting:
                self.sleep(self.settings.batch_poll_s)
        if expect_all:
            for cid, item in in_flight.items():
                if cid not in answered and item.key not in done and item.key not in again:
                    self._resubmit(item, "the batch ended without a result for it", emit, again)
        return again

    def _poll_error(self, batch_id: str, exc: anthropic.APIError) -> ClapError:
        if isinstance(exc, anthropic.AuthenticationError):
            return credentials_rejected(exc)
        reason, _ = describe_api_error(exc, self.client.max_retries)
        return ClapError(f"batch {batch_id} could not be polled or read ({reason}); its id is kept, and a rerun "
                         "with the same routes collects it")

    def _read(self, batch_id: str, in_flight: dict[str, _Route], budget: Budget,
              emit: Callable[[LabelOutcome], None], done: dict[str, LabelOutcome], again: dict[str, _Route],
              answered: set[str]) -> None:
        try:
            results = self.client.messages.batches.results(batch_id)
        except anthropic.APIError as exc:
            raise self._poll_error(batch_id, exc) from None
        try:
            for line in results:
                item = in_flight.get(line.custom_id)
                parsed = parse_custom_id(line.custom_id)
                if item is None or parsed is None or item.key in done:
                    continue  # not this run's, or already final (a resumed batch answered it too)
                answered.add(line.custom_id)
                again.pop(item.key, None)
                self._result(item, parsed[1], line.result, budget, emit, again)
        except anthropic.APIError as exc:  # the stream broke off: the batch stays pending, a rerun reads it again
            raise self._poll_error(batch_id, exc) from None
        finally:
            results.close()

    def _result(self, item: _Route, was_reask: bool, result: object, budget: Budget,
                emit: Callable[[LabelOutcome], None], again: dict[str, _Route]) -> None:
        route, key = item.route, item.key
        kind = getattr(result, "type", None)
        if kind == "succeeded":
            message = result.message  # type: ignore[attr-defined]
            used = response_usage(message)
            item.usage.append(used)
            budget.charge(used.dollars(self.model, batch=True))
            try:
                segments = validate_message(message, route, self.prompt.taxonomy, self.settings.structured)
            except LabelValidationError as exc:
                if was_reask:
                    first = f"{item.first_error}; after the re-ask: " if item.first_error else "after the re-ask: "
                    emit(LabelOutcome(route.route_id, key, (), issue=f"invalid answer twice: {first}{exc}",
                                      issue_kind="invalid_output", usage=tuple(item.usage), batch=True))
                else:
                    item.first_error = str(exc)
                    item.history = reask_turns(message, str(exc), self.settings.structured)
                    again[key] = item
                return
            emit(LabelOutcome(route.route_id, key, segments, usage=tuple(item.usage), batch=True))
        elif kind == "errored":
            error = result.error.error  # type: ignore[attr-defined]
            reason = f"{error.type}: {error.message}"
            if error.type in TRANSIENT_ERROR_TYPES:
                self._resubmit(item, reason, emit, again)
            else:
                emit(LabelOutcome(route.route_id, key, (), issue=f"batch request errored: {reason}",
                                  issue_kind="api_error", usage=tuple(item.usage), batch=True))
        else:  # expired (not processed within 24 h) or canceled
            self._resubmit(item, f"the batch request {kind}", emit, again)

    def _resubmit(self, item: _Route, reason: str, emit: Callable[[LabelOutcome], None],
                  again: dict[str, _Route]) -> None:
        if item.resubmits >= self.max_resubmits:
            emit(LabelOutcome(item.route.route_id, item.key, (), issue=f"{reason} (after {item.resubmits} "
                              "resubmission(s))", issue_kind="api_error", transient=True, usage=tuple(item.usage),
                              batch=True))
            return
        item.resubmits += 1
        again[item.key] = item
