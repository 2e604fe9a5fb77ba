"""Claude as a segment labeler, one Messages API request per route (sync mode), over the official SDK.

The SDK owns the transport policy: it retries 408/409/429/5xx (529 overloaded included) and connection failures
``max_retries`` times with exponential backoff, honouring Retry-After, and never retries 400/401/403/404/413. What
is left here is the labeling policy:

1. before each request (a re-ask included) the budget is checked and the client-side rate limit waited for; the
   requests in flight when the spend crosses the limit are paid all the same, so a run passes its budget by less
   than ``max_concurrency`` times its largest request's cost;
2. the answer is validated (``parse_segments``); an invalid one -- a rejected segment list, no tool call, an answer
   cut at ``max_tokens``, a refusal -- is re-asked once, with the rejected turn and the validation error in the
   conversation; a second invalid answer is an ``invalid_output`` issue, never a partial label;
3. an API error is the route's ``api_error`` issue (transient when the SDK's retries ran out on a retryable
   status or a connection failure) and never stops the other routes -- except a 401: the credentials are wrong for
   every route, and a cached per-route issue would outlive the fix (the request key does not see the key), so the
   run stops with :class:`CredentialsRejected` once the requests in flight are done.

The helpers below (validation, re-ask turns, usage, error classification) are shared with the batch path.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import CancelledError, ThreadPoolExecutor, as_completed
from typing import Any

import anthropic

from clap.errors import ClapError, InputFormatError
from clap.labeling.base import Budget, LabelOutcome
from clap.labeling.cost import Usage, prices_for
from clap.labeling.ratelimit import RateLimiter
from clap.labeling.request import LabelingInstructions, request_key, request_params
from clap.labeling.routes import RouteInput
from clap.labeling.segments import TOOL_NAME, LabelValidationError, Segment, parse_segments
from clap.labeling.settings import LabelSettings
from clap.labeling.taxonomy import Taxonomy

# stop reasons whose answer is not a whole one, with what the model is told on the re-ask
INCOMPLETE_STOPS = {
    "max_tokens": "the answer was cut off at max_tokens before it was complete; answer again, with shorter reasoning",
    "model_context_window_exceeded": "the answer was cut off at the end of the context window; answer again, "
                                     "with shorter reasoning",
    "refusal": "the answer was a refusal; this is a driving-scene labeling task: report the route's decision "
               "segments (an empty list when there is none)",
}


class CredentialsRejected(ClapError):
    """The API refused the credentials (HTTP 401): every request would fail the same way, so the run stops."""


def client_from_environment(settings: LabelSettings) -> anthropic.Anthropic:
    """The SDK's client as configured by the environment (ANTHROPIC_API_KEY or another credential the SDK reads,
    ANTHROPIC_BASE_URL), with the settings' retries and timeout; a ClapError when it found no credential."""
    try:
        client = anthropic.Anthropic(max_retries=settings.max_retries, timeout=settings.timeout_s)
    except anthropic.CredentialsError as exc:  # a profile or federation the environment names is broken
        raise ClapError(f"Anthropic credentials: {exc}") from None
    if client.api_key is None and client.auth_token is None and client.credentials is None:
        client.close()
        raise ClapError("no Anthropic credentials: set ANTHROPIC_API_KEY (and ANTHROPIC_BASE_URL for a gateway), "
                        "or label offline with the kinematic labeler")
    return client


def response_usage(message: anthropic.types.Message) -> Usage:
    u = message.usage
    return Usage(input_tokens=u.input_tokens, output_tokens=u.output_tokens,
                 cache_creation_input_tokens=u.cache_creation_input_tokens or 0,
                 cache_read_input_tokens=u.cache_read_input_tokens or 0)


def answer_of(message: anthropic.types.Message, structured: str) -> object:
    """The answer's raw segment list: the forced tool call's input, or (output_config) the JSON text."""
    hint = INCOMPLETE_STOPS.get(message.stop_reason or "")
    if hint is not None:
        raise LabelValidationError(f"stop_reason {message.stop_reason}: {hint}")
    if structured == "tool":
        calls = [b for b in message.content if b.type == "tool_use" and b.name == TOOL_NAME]
        if not calls:
            raise LabelValidationError(f"the answer holds no {TOOL_NAME} tool call; call {TOOL_NAME} with the "
                                       "route's segments")
        if len(calls) > 1:
            raise LabelValidationError(f"the answer calls {TOOL_NAME} {len(calls)} times; call it once, with "
                                       "every segment")
        return calls[0].input
    text = "".join(b.text for b in message.content if b.type == "text")
    if not text.strip():
        raise LabelValidationError("the answer holds no text; answer with the JSON object of the route's segments")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise LabelValidationError(f"the answer is not valid JSON ({exc.msg} at character {exc.pos}); answer with "
                                   "the JSON object of the route's segments only") from None
    except (ValueError, RecursionError) as exc:  # a number of thousands of digits; nesting past the parser's depth
        what = "nests deeper than a JSON parser reads" if isinstance(exc, RecursionError) else \
            "holds a number too long to read"
        raise LabelValidationError(f"the answer {what}; answer with the JSON object of the route's segments "
                                   "only") from None


def validate_message(message: anthropic.types.Message, route: RouteInput, taxonomy: Taxonomy,
                     structured: str) -> tuple[Segment, ...]:
    """The route's segments, or a LabelValidationError whose message the model is told on the re-ask."""
    return parse_segments(answer_of(message, structured), len(route.frames), taxonomy)


def _block_param(block: object) -> dict:
    """A response content block as an input block of the next request, unchanged."""
    b: Any = block
    if b.type == "text":
        return {"type": "text", "text": b.text}
    if b.type == "tool_use":
        return {"type": "tool_use", "id": b.id, "name": b.name, "input": b.input}
    return b.model_dump(mode="json", exclude_none=True)


def reask_turns(message: anthropic.types.Message, error: str, structured: str) -> list[dict]:
    """The turns a re-ask appends after the route's message: the rejected answer as returned, then the error.

    In tool mode every tool call of the answer gets its ``tool_result`` with ``is_error`` (the API requires one per
    call); an answer without a call gets the error as text. An answer with no content at all (a bare refusal)
    cannot be sent back as an empty assistant turn, so only the error turn follows (the API joins consecutive user
    turns).
    """
    note = f"Your answer was rejected: {error}."
    content = [_block_param(b) for b in message.content]
    turns: list[dict] = [{"role": "assistant", "content": content}] if content else []
    calls = [b for b in content if b["type"] == "tool_use"]
    if structured == "tool" and calls and content:
        reply = [{"type": "tool_result", "tool_use_id": c["id"], "is_error": True,
                  "content": f"{note} Call {TOOL_NAME} again with a corrected answer."} for c in calls]
    elif structured == "tool":
        reply = [{"type": "text", "text": f"{note} Call {TOOL_NAME} with a corrected answer."}]
    else:
        reply = [{"type": "text", "text": f"{note} Answer again with the corrected JSON object only."}]
    turns.append({"role": "user", "content": reply})
    return turns


def describe_api_error(exc: anthropic.APIError, max_retries: int) -> tuple[str, bool]:
    """(reason, transient) of a request the SDK gave up on."""
    if isinstance(exc, anthropic.APIStatusError):
        status = exc.status_code
        transient = status in (408, 409, 429) or status >= 500
        reason = f"HTTP {status} {exc.type or 'error'}: {exc.api_message or exc.message}"
        if transient:
            reason += f" (still failing after {max_retries} retries)"
        if exc.request_id:
            reason += f" [request-id {exc.request_id}]"
        return reason, transient
    if isinstance(exc, anthropic.APIConnectionError):
        return f"{type(exc).__name__}: {exc.message} (still failing after {max_retries} retries)", True
    return f"{type(exc).__name__}: {exc}", False


def credentials_rejected(exc: anthropic.AuthenticationError, finished: int | None = None) -> CredentialsRejected:
    done = "" if finished is None else f"; {finished} route(s) got an outcome before it, the rest were not sent"
    return CredentialsRejected(f"the Anthropic API refused the credentials (HTTP 401 {exc.type or 'error'}: "
                               f"{exc.api_message or exc.message}); check ANTHROPIC_API_KEY{done}")


def _usd(x: float) -> str:
    return f"${x:,.2f}" if x >= 1 else f"${x:.4f}"


def budget_outcome(route: RouteInput, key: str, budget: Budget, usage: Sequence[Usage] = (),
                   reask: bool = False, batch: bool = False) -> LabelOutcome:
    what = "the re-ask was not sent" if reask else "not sent"
    held = f", {_usd(budget.reserved)} reserved for requests in flight" if budget.reserved else ""
    limit = _usd(budget.limit) if budget.limit is not None else "none"
    return LabelOutcome(route.route_id, key, (), issue=f"{what}: the budget of {limit} is spent "
                        f"({_usd(budget.spent)} spent{held})", issue_kind="budget", transient=True,
                        usage=tuple(usage), batch=batch)


class _Aborted(Exception):
    """A route not sent because the run stopped (credentials rejected, or another route raised)."""


class ClaudeLabeler:
    """SegmentLabeler over ``client.messages.create``: ``settings.max_concurrency`` threads, one request per route
    (two with the re-ask), spaced by a requests-per-minute limiter.

    ``client``: an ``anthropic.Anthropic`` used as given (its own max_retries and timeout); None builds one from
    the environment with the settings' ``max_retries`` and ``timeout_s``. ``limiter``: defaults to
    ``RateLimiter(settings.requests_per_minute)``.
    """

    name = "claude"

    def __init__(self, settings: LabelSettings, instructions: LabelingInstructions, client: anthropic.Anthropic | None = None,
                 limiter: RateLimiter | None = None) -> None:
        prices_for(settings.model)  # an unknown model fails here, before anything is sent
        self.settings = settings
        self.instructions = instructions
        self.model = settings.model
        self.client = client if client is not None else client_from_environment(settings)
        self.limiter = limiter if limiter is not None else RateLimiter(settings.requests_per_minute)

    def request_key(self, route: RouteInput) -> str:
        return request_key(route, self.settings, self.instructions)

    def label(self, routes: Sequence[RouteInput], budget: Budget,
              on_outcome: Callable[[LabelOutcome], None] | None = None) -> list[LabelOutcome]:
        """One outcome per route, in completion order.

        ``on_outcome`` is called as each outcome is known, from the worker thread that got it, one call at a time,
        and before that worker sends anything else: an ``on_outcome`` that makes the answer durable bounds what a
        kill loses to the requests in flight (at most ``max_concurrency``). An exception it raises stops the run.

        Raises CredentialsRejected after the requests in flight are done when the API answers 401 (the outcomes
        already delivered through ``on_outcome`` stand); any other exception (an unreadable image) stops the run.
        """
        outcomes: list[LabelOutcome] = []
        abort = threading.Event()
        rejected: anthropic.AuthenticationError | None = None
        if not routes:
            return outcomes
        deliver_lock = threading.Lock()

        def one(route: RouteInput) -> LabelOutcome:
            outcome = self._label_one(route, budget, abort)
            if on_outcome is not None:
                with deliver_lock:
                    on_outcome(outcome)
            return outcome

        workers = min(self.settings.max_concurrency, len(routes))
        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="clap-claude") as pool:
            futures = [pool.submit(one, route) for route in routes]
            for future in as_completed(futures):
                try:
                    outcome = future.result()
                except (_Aborted, CancelledError):
                    continue
                except anthropic.AuthenticationError as exc:
                    abort.set()
                    for f in futures:
                        f.cancel()
                    rejected = rejected or exc
                    continue
                except BaseException:
                    abort.set()
                    for f in futures:
                        f.cancel()
                    raise
                outcomes.append(outcome)
        if rejected is not None:
            raise credentials_rejected(rejected, finished=len(outcomes))
        return outcomes

    def _send(self, params: dict) -> anthropic.types.Message:
        return self.client.messages.create(**params, extra_body={"temperature": self.settings.temperature})

    def _label_one(self, route: RouteInput, budget: Budget, abort: threading.Event) -> LabelOutcome:
        s = self.settings
        key = self.request_key(route)
        usage: list[Usage] = []
        # built once the first request is certain to go: a route the budget stops costs no image encoding
        params: dict | None = None
        errors: list[str] = []
        for attempt in range(2):
            # the budget is checked again after the rate-limit wait: other threads may have spent it meanwhile, and
            # checking it before too keeps routes the budget stops from queueing for a slot they will not use
            if abort.is_set():
                raise _Aborted
            if budget.exhausted():
                return budget_outcome(route, key, budget, usage, reask=attempt > 0)
            self.limiter.acquire()
            if abort.is_set():
                raise _Aborted
            if budget.exhausted():
                return budget_outcome(route, key, budget, usage, reask=attempt > 0)
            if params is None:
                try:
                    params = request_params(route, s, self.instructions)
                except InputFormatError as exc:  # this route's image: its issue, the others go on
                    return LabelOutcome(route.route_id, key, (), issue=str(exc), issue_kind="invalid_input")
            try:
                message = self._send(params)
            except anthropic.AuthenticationError:
                abort.set()  # here, not in the caller's thread: this worker's next route must not be sent
                raise
            except anthropic.APIError as exc:
                reason, transient = describe_api_error(exc, self.client.max_retries)
                return LabelOutcome(route.route_id, key, (), issue=reason, issue_kind="api_error",
                                    transient=transient, usage=tuple(usage))
            used = response_usage(message)
            usage.append(used)
            budget.charge(used.dollars(self.model, batch=False))
            try:
                segments = validate_message(message, route, self.instructions.taxonomy, s.structured)
            except LabelValidationError as exc:
                errors.append(str(exc))
                # the same request (its images encoded once) with the rejected turn and the error appended,
                # exactly what request_params(route, ..., history=turns) builds
                params = {**params, "messages": [*params["messages"], *reask_turns(message, str(exc), s.structured)]}
                continue
            return LabelOutcome(route.route_id, key, segments, usage=tuple(usage))
        return LabelOutcome(route.route_id, key, (), issue=f"invalid answer twice: {errors[0]}; after the re-ask: "
                            f"{errors[1]}", issue_kind="invalid_output", usage=tuple(usage))
