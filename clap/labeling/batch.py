"""Claude as a segment labeler through the Message Batches API: the same requests as the sync path at half price,
answered within 24 hours.

One run, as a recipe:

1. the run key: a hash of the routes' request keys; what an earlier run left under it is finished first: an intent
   whose batch id was never recorded is looked for through ``batches.list`` (created after the intent, with as many
   requests, and once it ends, exactly the intent's custom_ids) and adopted, or marked void when there is none;
   then the batches still pending are collected (a run that crashed between create and poll resumes instead of
   paying twice);
2. every route not answered by them becomes one batch request, ``custom_id`` derived from its request key; each
   request reserves its estimated cost (the dry run's estimate) from the budget before it joins a batch, and the
   first request the budget cannot cover stops the submitting; requests are packed into batches under
   ``batch_max_bytes`` (their JSON as the SDK sends it) and ``batch_max_requests``;
3. each batch's intent (run key, custom_ids, time) is recorded before ``batches.create`` is sent, and its id as
   soon as the create returns, before any poll;
4. batches are polled every ``batch_poll_s`` until ``processing_status == "ended"``, then their results (in any
   order) are joined on ``custom_id``, each settling its reservation on the real usage, and validated like the
   sync path's answers;
5. what needs another round goes into the next batches: an invalid answer is re-asked once with its conversation,
   a transiently errored, expired or canceled request is resubmitted, at most ``max_resubmits`` times per route;
   non-transient errors become ``api_error`` issues. Steps 2-5 repeat until no request is left.

The spend stays under the budget as far as the estimate holds: a round that costs more than it reserved can pass
the limit by the difference, and the next round reserves against the real spend.
"""

from __future__ import annotations

import json
import logging
import re
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone

import anthropic

from clap.errors import ClapError, InputFormatError
from clap.hashing import stable_hash
from clap.faults import commit_point
from clap.labeling.base import BatchIntent, BatchStore, Budget, LabelOutcome, MemoryBatchStore
from clap.labeling.claude import (budget_outcome, client_from_environment, credentials_rejected, describe_api_error,
                                  reask_turns, response_usage, validate_message)
from clap.labeling.cost import Usage, prices_for
from clap.labeling.plan import estimate_dollars
from clap.labeling.request import LabelingInstructions, request_key, request_params
from clap.labeling.routes import RouteInput
from clap.labeling.segments import LabelValidationError
from clap.labeling.settings import LabelSettings

log = logging.getLogger(__name__)

# the API's rule for a request's custom_id (Message Batches reference)
CUSTOM_ID_RE = re.compile(r"^[a-zA-Z0-9_-]{1,64}$")
# the error types of an errored batch result that say nothing about the request: resubmitted in the next batch
TRANSIENT_ERROR_TYPES = frozenset({"overloaded_error", "api_error", "rate_limit_error", "timeout_error"})
_REQUESTS_ENVELOPE = len(b'{"requests":[]}')
# how far a batch's created_at (the API's clock) may precede its intent's time (this machine's) and still be its
# batch: the clocks' skew, generously
INTENT_CLOCK_SKEW = timedelta(minutes=10)
# answers to a create that say the API made no batch and that another try may get past (a timeout before the
# request was read, a conflict, a rate limit, unavailable, overloaded); a 500, 502 or 504 may come after the batch
# was made, like a dropped connection, so those are never retried in place
CREATE_REFUSED_RETRYABLE = frozenset({408, 409, 429, 503, 529})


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
    reserved: float = 0.0  # dollars held from the budget for the request in flight

    @property
    def reask(self) -> bool:
        return bool(self.history)


class BatchLabeler:
    """SegmentLabeler over ``client.messages.batches`` (name "claude", priced at the batch discount).

    ``client``: as ClaudeLabeler's. ``store``: where batch ids wait for collection (default: in memory, which
    resumes nothing across processes). ``sleep``: between polls (tests inject one). ``max_resubmits``: how many
    times one route's request is resubmitted after a transient error, an expiry or a cancellation.
    ``output_tokens``: the answer length a reservation assumes (default: the settings' ``expected_output_tokens``;
    the flow passes the measured mean once ``label_usage`` has one).
    """

    name = "claude"

    def __init__(self, settings: LabelSettings, instructions: LabelingInstructions, client: anthropic.Anthropic | None = None,
                 store: BatchStore | None = None, sleep: Callable[[float], None] = time.sleep,
                 max_resubmits: int = 2, output_tokens: float | None = None) -> None:
        prices_for(settings.model)
        if max_resubmits < 0:
            raise ClapError(f"max_resubmits must be >= 0, not {max_resubmits}")
        self.settings = settings
        self.instructions = instructions
        self.model = settings.model
        self.client = client if client is not None else client_from_environment(settings)
        self.store: BatchStore = store if store is not None else MemoryBatchStore()
        self.sleep = sleep
        self.max_resubmits = max_resubmits
        self.output_tokens = output_tokens
        self._reserved_any = False  # a run's first reservation is priced with the prompt cache's write
        self._unsent: dict[frozenset[str], BatchIntent] = {}  # open intents that made no batch, by their requests
        self._created_any = False

    def request_key(self, route: RouteInput) -> str:
        return request_key(route, self.settings, self.instructions)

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
        self._reserved_any = False

        def emit(outcome: LabelOutcome) -> None:
            done[outcome.request_key] = outcome
            if on_outcome is not None:
                on_outcome(outcome)

        queue: dict[str, _Route] = {}
        self._unsent, self._created_any = {}, False
        for intent in store.open_intents(run_key):
            self._resolve_intent(store, run_key, intent)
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
        if self._created_any:  # these made no batch, and this run sent their requests otherwise: closed
            for intent in self._unsent.values():
                store.void(run_key, intent.intent_id)
        # else they stay open: a run that sends nothing (one that only collects, or is out of budget) leaves them
        # to the run that sends their requests
        return [done[k] for k in state if k in done]

    # -- an intent without a batch id ------------------------------------------------------------------------------

    def _resolve_intent(self, store: BatchStore, run_key: str, intent: BatchIntent) -> None:
        batch_id = self._find_batch(intent, store.known_batches())
        if batch_id is None:
            # sent again under the same intent when this run makes the same batch (as an unkilled run would have:
            # the tables then hold the same rows), else closed at the end of the run
            log.info("intent %s made no batch: its %d request(s) are submitted again", intent.intent_id,
                     len(intent.custom_ids))
            self._unsent[frozenset(intent.custom_ids)] = intent
        else:
            log.info("adopting batch %s, which intent %s created before its id was recorded", batch_id,
                     intent.intent_id)
            store.submitted(run_key, batch_id, intent.custom_ids, intent_id=intent.intent_id)

    def _find_batch(self, intent: BatchIntent, known: set[str]) -> str | None:
        """The batch ``intent``'s create made, or None. Candidates are the batches created since the intent (less
        the clocks' skew) with as many requests and no store's record; the one whose results hold exactly the
        intent's custom_ids is it (a candidate still in progress is waited for: its results tell)."""
        since = intent.at - INTENT_CLOCK_SKEW
        candidates: list[str] = []
        try:
            for batch in self.client.messages.batches.list(limit=100):  # newest first, every page
                if batch.created_at < since:
                    break
                c = batch.request_counts
                total = c.processing + c.succeeded + c.errored + c.canceled + c.expired
                if batch.id not in known and total == len(intent.custom_ids):
                    candidates.append(batch.id)
        except anthropic.APIError as exc:
            if isinstance(exc, anthropic.AuthenticationError):
                raise credentials_rejected(exc) from None
            reason, _ = describe_api_error(exc, self.client.max_retries)
            raise ClapError(f"batch intent {intent.intent_id}: the batches could not be listed to find the one it "
                            f"may have created ({reason}); a rerun looks again") from None
        wanted = set(intent.custom_ids)
        while candidates:
            waiting = []
            for batch_id in candidates:
                try:
                    batch = self.client.messages.batches.retrieve(batch_id)
                except anthropic.NotFoundError:
                    continue
                except anthropic.APIError as exc:
                    raise self._poll_error(batch_id, exc) from None
                if batch.processing_status != "ended":
                    waiting.append(batch_id)
                elif self._result_ids(batch_id) == wanted:
                    return batch_id
            candidates = waiting
            if candidates:
                self.sleep(self.settings.batch_poll_s)
        return None

    def _result_ids(self, batch_id: str) -> set[str]:
        try:
            results = self.client.messages.batches.results(batch_id)
            try:
                return {line.custom_id for line in results}
            finally:
                results.close()
        except anthropic.APIError as exc:
            raise self._poll_error(batch_id, exc) from None

    # -- submit ----------------------------------------------------------------------------------------------------

    def _reserve(self, item: _Route, budget: Budget) -> bool:
        cost = estimate_dollars(item.route, self.instructions, self.settings, self.output_tokens, item.history,
                                first=not self._reserved_any)
        if not budget.reserve(cost):
            return False
        self._reserved_any = True
        item.reserved = cost
        return True

    def _unreserve(self, item: _Route, budget: Budget) -> None:
        budget.release(item.reserved)
        item.reserved = 0.0

    def _submit(self, store: BatchStore, run_key: str, items: list[_Route], budget: Budget,
                emit: Callable[[LabelOutcome], None]) -> tuple[list[str], dict[str, _Route]]:
        """Create the batches of one round; (batch ids, custom_id -> route) of what was submitted."""
        s = self.settings
        batch_ids: list[str] = []
        in_flight: dict[str, _Route] = {}
        chunk: list[tuple[str, _Route, dict]] = []
        chunk_bytes = _REQUESTS_ENVELOPE
        stopped = False  # the budget refused a reservation: nothing after it is submitted

        def flush() -> None:
            nonlocal chunk, chunk_bytes
            if chunk:
                batch_id = self._create(store, run_key, chunk, budget, emit)
                if batch_id is not None:
                    batch_ids.append(batch_id)
                    in_flight.update({cid: item for cid, item, _ in chunk})
            chunk, chunk_bytes = [], _REQUESTS_ENVELOPE

        for item in items:
            stopped = stopped or not self._reserve(item, budget)
            if stopped:
                emit(budget_outcome(item.route, item.key, budget, item.usage, reask=item.reask, batch=True))
                continue
            cid = custom_id_for(item.key, item.reask)
            try:
                params = request_params(item.route, s, self.instructions, item.history)
            except InputFormatError as exc:  # this route's image: its issue, the others go on
                self._unreserve(item, budget)
                emit(LabelOutcome(item.route.route_id, item.key, (), issue=str(exc), issue_kind="invalid_input",
                                  usage=tuple(item.usage), batch=True))
                continue
            params["temperature"] = s.temperature  # a batch request's params take it directly
            request = {"custom_id": cid, "params": params}
            size = request_bytes(request)
            if size + _REQUESTS_ENVELOPE > s.batch_max_bytes:
                self._unreserve(item, budget)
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

    def _create(self, store: BatchStore, run_key: str, chunk: list[tuple[str, _Route, dict]], budget: Budget,
                emit: Callable[[LabelOutcome], None]) -> str | None:
        cids = tuple(cid for cid, _, _ in chunk)
        intent = self._unsent.pop(frozenset(cids), None)  # an earlier run's intent for these very requests, which
        # made no batch (in any order: a resumed run lists its routes sorted)
        if intent is None:
            intent = BatchIntent(uuid.uuid4().hex, cids, datetime.now(timezone.utc))
            # durable before the create is sent: from here on a kill leaves a trace a rerun follows to the batch
            store.intend(run_key, intent)
        try:
            batch = self._create_once([request for _, _, request in chunk])
        except anthropic.APIError as exc:
            if _made_no_batch(exc):
                store.void(run_key, intent.intent_id)
            # else (no answer, or one that may follow the batch's making) the batch may exist: the intent stays
            # open and the next run looks for it before it sends these routes again
            for _, item, _ in chunk:
                self._unreserve(item, budget)
            if isinstance(exc, anthropic.AuthenticationError):
                raise credentials_rejected(exc) from None
            reason, transient = describe_api_error(exc, self.client.max_retries)
            for _, item, _ in chunk:
                emit(LabelOutcome(item.route.route_id, item.key, (), issue=f"batch not created: {reason}",
                                  issue_kind="api_error", transient=transient, usage=tuple(item.usage), batch=True))
            return None
        # the batch exists and is paid for, and only this process knows its id yet
        self._created_any = True
        commit_point("label:batch:created")
        # recorded before the first poll: from here on a crash resumes this batch instead of paying for it again
        store.submitted(run_key, batch.id, cids, intent_id=intent.intent_id)
        log.info("submitted batch %s with %d request(s)", batch.id, len(chunk))
        return batch.id

    def _create_once(self, requests: list[dict]) -> anthropic.types.messages.MessageBatch:
        """``batches.create`` without the SDK's retries, which would send the create again after a timeout and so
        could make (and bill) the batch twice: only an answer that says no batch was made is tried again, up to
        the client's ``max_retries`` times, after the wait the API asks for."""
        once = self.client.with_options(max_retries=0)
        for attempt in range(self.client.max_retries + 1):
            try:
                return once.messages.batches.create(requests=requests)
            except anthropic.APIStatusError as exc:
                if exc.status_code not in CREATE_REFUSED_RETRYABLE or attempt == self.client.max_retries:
                    raise
                self.sleep(_retry_wait(exc, attempt))
        raise AssertionError("unreachable: the last attempt returns or raises")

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
                # its answers are read, not yet committed: the batch stays pending, a rerun reads it again
                commit_point("label:batch:read")
                store.collected(run_key, batch_id)
            waiting = still
            if waiting:
                self.sleep(self.settings.batch_poll_s)
        if expect_all:
            for cid, item in in_flight.items():
                if cid not in answered and item.key not in done and item.key not in again:
                    self._unreserve(item, budget)  # no result, no bill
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
            budget.settle(item.reserved, used.dollars(self.model, batch=True))  # the real cost replaces the estimate
            item.reserved = 0.0
            try:
                segments = validate_message(message, route, self.instructions.taxonomy, self.settings.structured)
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
            self._unreserve(item, budget)  # an errored request is not billed
            error = result.error.error  # type: ignore[attr-defined]
            reason = f"{error.type}: {error.message}"
            if error.type in TRANSIENT_ERROR_TYPES:
                self._resubmit(item, reason, emit, again)
            else:
                emit(LabelOutcome(route.route_id, key, (), issue=f"batch request errored: {reason}",
                                  issue_kind="api_error", usage=tuple(item.usage), batch=True))
        else:  # expired (not processed within 24 h) or canceled: not billed
            self._unreserve(item, budget)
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


def _made_no_batch(exc: anthropic.APIError) -> bool:
    """Whether a failed create's error says the API made no batch: any 4xx, or unavailable / overloaded."""
    return isinstance(exc, anthropic.APIStatusError) and (exc.status_code < 500 or exc.status_code in (503, 529))


def _retry_wait(exc: anthropic.APIStatusError, attempt: int) -> float:
    """Seconds before the next create: the server's retry-after-ms or retry-after, else 0.5 s doubling to 8 s."""
    headers = exc.response.headers
    for name, scale in (("retry-after-ms", 1e-3), ("retry-after", 1.0)):
        try:
            return max(0.0, min(float(headers.get(name)) * scale, 60.0))
        except (TypeError, ValueError):
            continue
    return min(0.5 * 2 ** attempt, 8.0)
