"""A fake Anthropic Messages API behind the SDK's own transport hook, and an answerer that labels from the oracle.

``make_client(api)`` returns a real ``anthropic.Anthropic`` whose httpx2 client has a ``MockTransport`` calling
``api``: the SDK's serialisation, retries (with the Retry-After the fake sends), error classes and response parsing
all run for real, and nothing leaves the process. The fake serves

- ``POST /v1/messages``: the next scripted reply (``api.script([...])``), else ``answer_fn(request_json)``;
- ``POST /v1/messages/batches``, ``GET /v1/messages/batches/{id}`` (``in_progress`` for ``in_progress_polls`` polls,
  then ``ended`` with a ``results_url``) and that URL's JSONL results, never in submission order;
- ``GET /v1/messages/batches``: the batches, most recently created first, in pages as the API pages them
  (``limit`` 1-1000, default 20; ``after_id`` for the page after an id, ``before_id`` for the page before it;
  ``has_more``, ``first_id``, ``last_id``), each with its ``created_at`` from the fake's ``now``;

and records every request it got (``api.requests``, bodies parsed) so tests count and inspect them. Batch ids are
unique across fakes, as the API's are across an account (``api.batch_id_prefix`` then a count).

Error replies carry ``retry-after-ms`` (1 ms by default): the SDK waits what the server asks, so retries in tests
take milliseconds without patching the SDK.
"""

from __future__ import annotations

import hashlib
import json
import random
import re
import threading
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from typing import Any

import anthropic
import httpx2

from clap.labeling.segments import TOOL_NAME

FAKE_BASE_URL = "http://fake"
ERROR_TYPES = {400: "invalid_request_error", 401: "authentication_error", 402: "billing_error",
               403: "permission_error", 404: "not_found_error", 413: "request_too_large", 429: "rate_limit_error",
               500: "api_error", 504: "timeout_error", 529: "overloaded_error"}
DEFAULT_LABEL = "speed_adapt__lane_keep__none__medium"
_ROUTE_LINE = re.compile(r"^Route (.+?) with (\d+) frames\.")


# -- replies ---------------------------------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Reply:
    """One scripted answer of ``POST /v1/messages``; build it with the functions below."""

    kind: str  # "status", "answer", "text", "message", "disconnect"
    code: int = 200
    error_type: str | None = None
    error_message: str | None = None
    retry_after_s: float | None = None
    headers: tuple[tuple[str, str], ...] = ()
    tool_input: object = None
    text: str | None = None
    stop_reason: str | None = None
    usage: Mapping[str, int] | None = None
    message: Mapping[str, Any] | None = None


def status(code: int, *, error_type: str | None = None, message: str | None = None,
           retry_after_s: float | None = 0.001, headers: Mapping[str, str] | None = None) -> Reply:
    """An error response: the API's JSON error body; ``retry-after-ms`` (and ``retry-after``, whole seconds) when
    ``retry_after_s`` is not None (``retry_after_s=0`` sends ``retry-after: 0``, so the SDK backs off itself)."""
    return Reply("status", code=code, error_type=error_type or ERROR_TYPES.get(code, "api_error"),
                 error_message=message, retry_after_s=retry_after_s, headers=tuple((headers or {}).items()))


def answer(tool_input: object, *, stop_reason: str | None = None, usage: Mapping[str, int] | None = None) -> Reply:
    """The model's answer: a ``report_segments`` tool call (stop ``tool_use``), or, when the request asks for
    ``output_config``, the same object as JSON text (stop ``end_turn``). A list is wrapped as ``{"segments": ...}``."""
    if isinstance(tool_input, list):
        tool_input = {"segments": tool_input}
    return Reply("answer", tool_input=tool_input, stop_reason=stop_reason, usage=usage)


def text_reply(text: str, *, stop_reason: str = "end_turn", usage: Mapping[str, int] | None = None) -> Reply:
    """A text-only answer (no tool call)."""
    return Reply("text", text=text, stop_reason=stop_reason, usage=usage)


def refusal(text: str = "I can't help with that.") -> Reply:
    return text_reply(text, stop_reason="refusal")


def truncated(tool_input: object = None) -> Reply:
    """An answer cut at max_tokens: a partial tool call when ``tool_input`` is given, else a cut-off text."""
    if tool_input is None:
        return text_reply('{"segments": [{"start_frame": 2, "end_fr', stop_reason="max_tokens")
    return answer(tool_input, stop_reason="max_tokens")


def disconnect() -> Reply:
    """The connection drops before a response (the SDK's APIConnectionError)."""
    return Reply("disconnect")


def segment(start: int, end: int, label: str = "speed_adapt__nudge_out__odd_construction__low",
            reasoning: str = "cones narrow the lane ahead") -> dict:
    """One segment of a tool input, from a fine label ``long__lat__component__uncertainty``."""
    longitudinal, lateral, component, uncertainty = label.split("__")
    return {"start_frame": start, "end_frame": end, "longitudinal": longitudinal, "lateral": lateral,
            "component": component, "uncertainty": uncertainty, "reasoning": reasoning}


def route_id_of(request_json: Mapping[str, Any]) -> tuple[str, int]:
    """(route id, frame count) from the request's first text, ``map_text``: "Route {id} with {n} frames. ..."."""
    first = request_json["messages"][0]["content"][0]["text"]
    m = _ROUTE_LINE.match(first)
    if m is None:
        raise ValueError(f"the request's first text does not name a route: {first[:80]!r}")
    return m.group(1), int(m.group(2))


# -- the API ---------------------------------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Recorded:
    method: str
    path: str
    body: Any  # the parsed JSON body, None for a GET
    headers: Mapping[str, str]
    t: float | None = None  # the fake's clock when it was received (when one is given)


@dataclass(slots=True, eq=False)
class FakeBatch:
    id: str
    custom_ids: tuple[str, ...]
    results: list[dict]  # JSONL lines, in the order they are served
    created_at: datetime
    polls: int = 0
    ended_at: datetime | None = None

    @property
    def ended(self) -> bool:
        return self.ended_at is not None


def _rfc3339(t: datetime) -> str:
    return t.astimezone(timezone.utc).isoformat(timespec="microseconds").replace("+00:00", "Z")


def _utc_now() -> datetime:
    return datetime.now(timezone.utc)


def _empty_answer(request_json: Mapping[str, Any]) -> object:
    return {"segments": []}


class FakeMessagesAPI:
    """The handler of a ``httpx2.MockTransport`` (thread-safe).

    ``answer_fn(request_json)`` answers what is not scripted (and every batch request): a tool input, or a
    ``Reply``. ``in_progress_polls``: how many retrieves of a batch see ``in_progress`` before it ends. ``usage``:
    the token counts of every answer (the first answer also writes ``prefix_tokens`` to the prompt cache, later ones
    read them). ``clock``: stamps each recorded request. ``now``: the API's wall clock (UTC), for a batch's
    ``created_at`` and ``ended_at``.
    """

    def __init__(self, answer_fn: Callable[[Mapping[str, Any]], object] | None = None, *, in_progress_polls: int = 1,
                 seed: int = 0, input_tokens: int = 6200, output_tokens: int = 320, prefix_tokens: int = 2100,
                 clock: Callable[[], float] | None = None, now: Callable[[], datetime] = _utc_now) -> None:
        self.answer_fn = answer_fn or _empty_answer
        # where the fake lives: the transport's pretend host, or the loopback address messages_server.serve gives it
        self.base_url = FAKE_BASE_URL
        self.in_progress_polls = in_progress_polls
        self.input_tokens, self.output_tokens, self.prefix_tokens = input_tokens, output_tokens, prefix_tokens
        self.clock = clock
        self.now = now
        self.requests: list[Recorded] = []
        self.batches: dict[str, FakeBatch] = {}
        self.foreign: list[str] = []  # URLs of requests to any host but the fake's
        self.handler_errors: list[str] = []
        self._queue: list[Reply] = []
        self._create_queue: list[Reply] = []
        self._batch_once: dict[str, list[str]] = {}
        self._rng = random.Random(seed)
        # the API's batch ids are unique across an account: two fakes (two tests' servers) writing to one catalog
        # must not hand out the same id, which a store would take for a batch it already knows
        self.batch_id_prefix = f"msgbatch_fake{uuid.uuid4().hex[:12]}_"
        self._lock = threading.Lock()
        self._n = 0
        self._cache_written = False

    # -- scripting and inspection

    def script(self, replies: Iterable[Reply]) -> None:
        """Queue replies for the next ``POST /v1/messages`` requests, in order (batches do not take them)."""
        with self._lock:
            self._queue.extend(replies)

    def script_creates(self, replies: Iterable[Reply]) -> None:
        """Queue error replies (``status(...)``) for the next ``POST /v1/messages/batches`` requests."""
        with self._lock:
            self._create_queue.extend(replies)

    def error_in_batch_once(self, custom_ids: Iterable[str], kind: str = "overloaded_error") -> None:
        """The next batch holding each of ``custom_ids`` gives it this result instead of an answer: ``kind`` is an
        error type (``overloaded_error``, ``invalid_request_error``, ...), ``expired`` or ``canceled``. Called
        again before that batch, the second kind is for the batch after it."""
        with self._lock:
            for cid in custom_ids:
                self._batch_once.setdefault(cid, []).append(kind)

    @property
    def message_requests(self) -> list[dict]:
        """Bodies of every ``POST /v1/messages``, in arrival order (SDK retries included)."""
        return [r.body for r in self.requests if r.method == "POST" and r.path == "/v1/messages"]

    @property
    def batch_creates(self) -> list[dict]:
        return [r.body for r in self.requests if r.method == "POST" and r.path == "/v1/messages/batches"]

    @property
    def polls(self) -> int:
        """Retrieves of one batch (not its results, not the list)."""
        return sum(1 for r in self.requests if r.method == "GET" and r.path.startswith("/v1/messages/batches/")
                   and not r.path.endswith("/results"))

    @property
    def batch_lists(self) -> int:
        """Requests of the batch list (one per page)."""
        return sum(1 for r in self.requests if r.method == "GET" and r.path == "/v1/messages/batches")

    # -- the transport handler

    def __call__(self, request: httpx2.Request) -> httpx2.Response:
        if request.url.host != httpx2.URL(self.base_url).host:
            with self._lock:
                self.foreign.append(str(request.url))
            return self._error(400, "invalid_request_error", f"fake: refused a request to {request.url.host}",
                               retry_after_s=None)
        body = json.loads(request.content) if request.content else None
        with self._lock:
            self.requests.append(Recorded(request.method, request.url.path, body, dict(request.headers),
                                          self.clock() if self.clock else None))
            reply = self._queue.pop(0) if request.url.path == "/v1/messages" and self._queue else None
            if request.method == "POST" and request.url.path == "/v1/messages/batches" and self._create_queue:
                reply = self._create_queue.pop(0)
        path, method = request.url.path, request.method
        if method == "POST" and path == "/v1/messages":
            if reply is None:
                reply = self._answer(body)
                if isinstance(reply, httpx2.Response):
                    return reply
            return self._respond(reply, body)
        if method == "POST" and path == "/v1/messages/batches":
            return self._respond(reply, body) if reply is not None else self._create_batch(body)
        if method == "GET" and path == "/v1/messages/batches":
            return self._list_batches(request.url.params)
        m = re.fullmatch(r"/v1/messages/batches/([A-Za-z0-9_]+)(/results)?", path)
        if method == "GET" and m:
            return self._batch_results(m.group(1)) if m.group(2) else self._retrieve(m.group(1))
        return self._error(404, "not_found_error", f"fake: no route {method} {path}", retry_after_s=None)

    def _answer(self, body: Mapping[str, Any]) -> Reply | httpx2.Response:
        try:
            out = self.answer_fn(body)
        except Exception as exc:  # a test's answer_fn bug: a clear 400, not a retried connection error
            with self._lock:
                self.handler_errors.append(f"{type(exc).__name__}: {exc}")
            return self._error(400, "invalid_request_error", f"fake: answer_fn failed: {exc}", retry_after_s=None)
        return out if isinstance(out, Reply) else answer(out)

    def _respond(self, reply: Reply, body: Mapping[str, Any]) -> httpx2.Response:
        if reply.kind == "disconnect":
            raise httpx2.ConnectError("fake: connection dropped")
        if reply.kind == "status":
            return self._error(reply.code, reply.error_type or "api_error", reply.error_message,
                               reply.retry_after_s, dict(reply.headers))
        return httpx2.Response(200, json=self._message(reply, body), headers={"request-id": self._id("req")})

    def _message(self, reply: Reply, body: Mapping[str, Any]) -> dict:
        """A Messages API response, as the API writes it."""
        if reply.kind == "message":
            return dict(reply.message or {})
        if reply.kind == "text":
            content: list[dict] = [{"type": "text", "text": reply.text or ""}]
            stop = reply.stop_reason or "end_turn"
        elif "output_config" in body:
            content = [{"type": "text", "text": json.dumps(reply.tool_input)}]
            stop = reply.stop_reason or "end_turn"
        else:
            name = (body.get("tool_choice") or {}).get("name", TOOL_NAME)
            content = [{"type": "tool_use", "id": self._id("toolu"), "name": name, "input": reply.tool_input}]
            stop = reply.stop_reason or "tool_use"
        with self._lock:
            first, self._cache_written = not self._cache_written, True
        usage = {"input_tokens": self.input_tokens, "output_tokens": self.output_tokens,
                 "cache_creation_input_tokens": self.prefix_tokens if first else 0,
                 "cache_read_input_tokens": 0 if first else self.prefix_tokens,
                 **(reply.usage or {})}
        return {"id": self._id("msg"), "type": "message", "role": "assistant", "model": body.get("model", "?"),
                "content": content, "stop_reason": stop, "stop_sequence": None, "usage": usage}

    def _error(self, code: int, error_type: str, message: str | None, retry_after_s: float | None = 0.001,
               headers: Mapping[str, str] | None = None) -> httpx2.Response:
        out = {"request-id": self._id("req"), **(headers or {})}
        if retry_after_s is not None:
            out.setdefault("retry-after-ms", f"{retry_after_s * 1000:g}")
            out.setdefault("retry-after", str(int(retry_after_s + 0.999)))
        text = message or {"overloaded_error": "Overloaded", "rate_limit_error": "Number of requests has exceeded "
                           "your per-minute rate limit"}.get(error_type, f"fake {error_type}")
        return httpx2.Response(code, json={"type": "error", "error": {"type": error_type, "message": text},
                                           "request_id": out["request-id"]}, headers=out)

    def _id(self, prefix: str) -> str:
        with self._lock:
            self._n += 1
            return f"{prefix}_fake{self._n:08d}"

    # -- batches

    def _create_batch(self, body: Mapping[str, Any]) -> httpx2.Response:
        requests = body.get("requests") or []
        cids = [r.get("custom_id", "") for r in requests]
        bad = [c for c in cids if not re.fullmatch(r"[a-zA-Z0-9_-]{1,64}", c)]
        if bad or len(set(cids)) != len(cids) or not requests:
            why = f"custom_id {bad[0]!r} is invalid" if bad else "custom_ids must be unique" if requests else \
                "requests: at least one"
            return self._error(400, "invalid_request_error", f"fake: {why}", retry_after_s=None)
        lines = []
        for cid, r in zip(cids, requests):
            with self._lock:
                kinds = self._batch_once.get(cid)
                once = kinds.pop(0) if kinds else None
            if once in ("expired", "canceled"):
                lines.append({"custom_id": cid, "result": {"type": once}})
            elif once is not None:
                lines.append({"custom_id": cid, "result": {"type": "errored", "error": {
                    "type": "error", "error": {"type": once, "message": f"fake {once}"}}}})
            else:
                reply = self._answer(r["params"])
                if isinstance(reply, httpx2.Response):  # answer_fn failed
                    lines.append({"custom_id": cid, "result": {"type": "errored", "error": reply.json()}})
                elif reply.kind == "status":
                    lines.append({"custom_id": cid, "result": {"type": "errored", "error": {
                        "type": "error", "error": {"type": reply.error_type, "message": reply.error_message or
                                                   f"fake {reply.error_type}"}}}})
                else:
                    lines.append({"custom_id": cid, "result": {"type": "succeeded",
                                                               "message": self._message(reply, r["params"])}})
        with self._lock:
            order = list(range(len(lines)))
            self._rng.shuffle(order)
            if len(order) > 1 and order == sorted(order):
                order = order[1:] + order[:1]  # never in submission order: a join must not rely on it
            batch = FakeBatch(f"{self.batch_id_prefix}{len(self.batches) + 1:06d}", tuple(cids),
                              [lines[i] for i in order], self.now())
            self.batches[batch.id] = batch
        return httpx2.Response(200, json=self._batch_json(batch))

    def _retrieve(self, batch_id: str) -> httpx2.Response:
        batch = self.batches.get(batch_id)
        if batch is None:
            return self._error(404, "not_found_error", f"fake: no batch {batch_id}", retry_after_s=None)
        with self._lock:
            batch.polls += 1
            if batch.ended_at is None and batch.polls > self.in_progress_polls:
                batch.ended_at = self.now()
        return httpx2.Response(200, json=self._batch_json(batch))

    def _list_batches(self, params: Mapping[str, str]) -> httpx2.Response:
        try:
            limit = int(params.get("limit", 20))
        except ValueError:
            limit = 0
        if not 1 <= limit <= 1000:
            return self._error(400, "invalid_request_error", f"fake: limit must be 1-1000, not {params.get('limit')}",
                               retry_after_s=None)
        with self._lock:
            newest_first = list(reversed(self.batches.values()))  # created in order: the last one is the newest
        ids = [b.id for b in newest_first]
        after, before = params.get("after_id"), params.get("before_id")
        for cursor in (after, before):
            if cursor is not None and cursor not in ids:
                return self._error(400, "invalid_request_error", f"fake: no batch {cursor} to page from",
                                   retry_after_s=None)
        if after is not None:
            start = ids.index(after) + 1
            page, more = newest_first[start:start + limit], start + limit < len(ids)
        elif before is not None:
            end = ids.index(before)
            start = max(0, end - limit)
            page, more = newest_first[start:end], start > 0
        else:
            page, more = newest_first[:limit], limit < len(ids)
        return httpx2.Response(200, json={"data": [self._batch_json(b) for b in page], "has_more": more,
                                          "first_id": page[0].id if page else None,
                                          "last_id": page[-1].id if page else None})

    def _batch_results(self, batch_id: str) -> httpx2.Response:
        batch = self.batches.get(batch_id)
        if batch is None or not batch.ended:
            return self._error(404, "not_found_error", f"fake: batch {batch_id} has no results yet",
                               retry_after_s=None)
        data = "".join(json.dumps(line) + "\n" for line in batch.results).encode()
        return httpx2.Response(200, content=data, headers={"content-type": "application/binary"})

    def _batch_json(self, batch: FakeBatch) -> dict:
        counts = {"processing": len(batch.custom_ids), "succeeded": 0, "errored": 0, "canceled": 0, "expired": 0}
        if batch.ended:
            counts["processing"] = 0
            for line in batch.results:
                counts[line["result"]["type"]] += 1
        return {"id": batch.id, "type": "message_batch",
                "processing_status": "ended" if batch.ended else "in_progress", "request_counts": counts,
                "created_at": _rfc3339(batch.created_at), "expires_at": _rfc3339(batch.created_at + timedelta(days=1)),
                "ended_at": _rfc3339(batch.ended_at) if batch.ended_at else None, "archived_at": None,
                "cancel_initiated_at": None,
                "results_url": f"{self.base_url}/v1/messages/batches/{batch.id}/results" if batch.ended else None}


def make_client(api: FakeMessagesAPI, max_retries: int = 2, timeout: float = 10.0) -> anthropic.Anthropic:
    """A real SDK client whose every request goes to ``api`` (no socket is opened)."""
    return anthropic.Anthropic(api_key="test", base_url=FAKE_BASE_URL, max_retries=max_retries, timeout=timeout,
                               http_client=httpx2.Client(transport=httpx2.MockTransport(api)))


# -- the oracle answerer ---------------------------------------------------------------------------------------------

FrameTruth = tuple[bool, "str | None"]  # (is_challenging, fine_label) of one frame


@dataclass(slots=True)
class OracleAnswerer:
    """An ``answer_fn`` that labels a route as a good but imperfect model would: from the synthetic world's oracle.

    ``frames``: route id -> per frame (is_challenging, fine_label), in the route's frame order (``from_oracle``
    builds it from ``oracle/labels.parquet``); the model never sees tokens, the route id is read from the request's
    first text line. The truth is one segment per maximal run of challenging frames with one fine label (a run
    whose label changes is split there), labelled with the fine label's four parts (``default_label`` where the
    oracle has none: a challenging frame in an ordinary roadblock). Noise, drawn from a generator seeded by
    (``seed``, route id), so a route always gets the same answer (its re-ask too):

    - ``p_shift``: a segment's start or end moves by 1 or 2 frames (either way, clipped to the route);
    - ``p_drop``: a segment is left out;
    - ``p_spurious``: a normal run gets an extra segment of 1-3 frames, labelled like one of the world's segments.

    The defaults (0.15 / 0.1 / 0.1) are a small, stated error rate, not a measured model's: a benchmark that uses
    this answerer measures the pipeline under that noise and should say so.
    """

    frames: Mapping[str, Sequence[FrameTruth]]
    seed: int = 0
    p_shift: float = 0.15
    p_drop: float = 0.1
    p_spurious: float = 0.1
    default_label: str = DEFAULT_LABEL
    _spurious_labels: tuple[str, ...] = field(default=(), init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("p_shift", "p_drop", "p_spurious"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], not {getattr(self, name)}")
        seen = {label or self.default_label for truth in self.frames.values() for c, label in truth if c}
        self._spurious_labels = tuple(sorted(seen)) or (self.default_label,)

    @classmethod
    def from_oracle(cls, labels: Any, routes: Sequence[Any], **kwargs: Any) -> OracleAnswerer:
        """From the oracle table (a DataFrame with token, is_challenging, fine_label) and the RouteInputs."""
        by_token = {t: (bool(c), f if isinstance(f, str) else None)
                    for t, c, f in zip(labels.token, labels.is_challenging, labels.fine_label)}
        missing = [(r.route_id, t) for r in routes for t in r.tokens if t not in by_token]
        if missing:
            raise ValueError(f"route {missing[0][0]}: frame {missing[0][1]} is not in the oracle")
        return cls({r.route_id: [by_token[t] for t in r.tokens] for r in routes}, **kwargs)

    def __call__(self, request_json: Mapping[str, Any]) -> dict:
        route_id, n = route_id_of(request_json)
        if route_id not in self.frames:
            raise KeyError(f"the oracle answerer knows no route {route_id!r}")
        if len(self.frames[route_id]) != n:
            raise ValueError(f"route {route_id}: the request has {n} frames, the oracle {len(self.frames[route_id])}")
        return {"segments": self.segments_for(route_id)}

    def truth(self, route_id: str) -> list[tuple[int, int, str]]:
        """(start, end, fine label) of each noiseless segment."""
        out: list[tuple[int, int, str]] = []
        for i, (challenging, label) in enumerate(self.frames[route_id]):
            label = label or self.default_label
            if not challenging:
                continue
            if out and out[-1][1] == i - 1 and out[-1][2] == label:
                out[-1] = (out[-1][0], i, label)
            else:
                out.append((i, i, label))
        return out

    def segments_for(self, route_id: str) -> list[dict]:
        truth = self.frames[route_id]
        n = len(truth)
        digest = hashlib.blake2b(f"{self.seed}:{route_id}".encode(), digest_size=8).digest()
        rng = random.Random(int.from_bytes(digest, "big"))
        out: list[list] = []
        for start, end, label in self.truth(route_id):
            drop, shift = rng.random() < self.p_drop, rng.random() < self.p_shift
            delta, move_start = rng.choice((-2, -1, 1, 2)), rng.random() < 0.5
            if drop:
                continue
            if shift:
                if move_start:
                    start = min(max(0, start + delta), end)
                else:
                    end = max(min(n - 1, end + delta), start)
            out.append([start, end, label, "oracle segment"])
        normal_runs, run_start = [], None
        for i, (challenging, _) in enumerate([*truth, (True, None)]):
            if not challenging and run_start is None:
                run_start = i
            elif challenging and run_start is not None:
                normal_runs.append((run_start, i - 1))
                run_start = None
        for lo, hi in normal_runs:
            add = rng.random() < self.p_spurious
            length = rng.randint(1, min(3, hi - lo + 1))
            start = rng.randint(lo, hi - length + 1)
            label = rng.choice(self._spurious_labels)
            if add:
                out.append([start, start + length - 1, label, "spurious segment"])
        out.sort(key=lambda s: (s[0], s[1]))
        kept: list[list] = []
        for s in out:  # a shifted boundary may reach a neighbour: the later segment gives way
            if kept and s[0] <= kept[-1][1]:
                s[0] = kept[-1][1] + 1
            if s[0] <= s[1]:
                kept.append(s)
        return [segment(s, e, label, reasoning) for s, e, label, reasoning in kept]
