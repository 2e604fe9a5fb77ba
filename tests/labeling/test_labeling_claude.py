"""The Claude labelers (sync and Message Batches) through the real SDK over a fake transport: retries, re-asks,
errors, budget, rate limit, batch rounds and resume. No request leaves the process: the client's base URL is the
fake's, the fake refuses any other host, and sockets cannot connect while these tests run."""

from __future__ import annotations

import json
import socket
import sys
import threading
import types
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

try:
    from clap.navsim.map_context import MapContext
except ModuleNotFoundError as exc:  # written alongside this module; its announced interface until it lands
    if exc.name != "clap.navsim.map_context":
        raise

    @dataclass(frozen=True, slots=True)
    class MapContext:  # type: ignore[no-redef]
        intersection: str
        lane_count: str
        road_type: str

    _stub = types.ModuleType("clap.navsim.map_context")
    _stub.MapContext = MapContext
    _stub.map_context_for = lambda contexts, roadblock_id: contexts[roadblock_id]
    sys.modules["clap.navsim.map_context"] = _stub

from clap.errors import ClapError  # noqa: E402
from clap.labeling.base import Budget, MemoryBatchStore  # noqa: E402
from clap.labeling.batch import (BatchLabeler, custom_id_for, parse_custom_id, request_bytes,  # noqa: E402
                                 run_key_for)
from clap.labeling.claude import ClaudeLabeler, CredentialsRejected  # noqa: E402
from clap.labeling.cost import Usage  # noqa: E402
from tests.fakes.messages_api import (FAKE_BASE_URL, FakeMessagesAPI, OracleAnswerer, answer, disconnect,  # noqa: E402
                                    make_client, refusal, route_id_of, segment, status, text_reply, truncated)
from clap.labeling.ratelimit import RateLimiter  # noqa: E402
from clap.labeling.request import LabelingInstructions, request_key, request_params  # noqa: E402
from clap.labeling.routes import RouteFrame, RouteInput  # noqa: E402
from clap.labeling.settings import LabelSettings  # noqa: E402
from clap.labeling.taxonomy import load_taxonomy, instructions_hash, system_text  # noqa: E402

N_FRAMES = 6
CONES = "speed_adapt__nudge_out__odd_construction__low"
STOP = "stop_static__lane_keep__yield_stop_high__low"


@pytest.fixture(autouse=True)
def no_sockets(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("a labeling test tried to open a network connection")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


@pytest.fixture
def api():
    fake = FakeMessagesAPI(answer_fn=by_route)
    yield fake
    assert fake.foreign == [], "a request went to another host than the fake's"
    assert fake.handler_errors == []


@pytest.fixture(scope="module")
def instructions() -> LabelingInstructions:
    taxonomy = load_taxonomy()
    return LabelingInstructions(system_text(), taxonomy, instructions_hash(taxonomy))


@pytest.fixture(scope="module")
def routes(tmp_path_factory) -> list[RouteInput]:
    root = tmp_path_factory.mktemp("frames")
    return [make_route(root, f"log0__rb{k}__{k}", seed=k) for k in range(3)]


def make_route(root: Path, route_id: str, seed: int, n: int = N_FRAMES) -> RouteInput:
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        path = root / f"{route_id}_{i}.jpg"
        assert cv2.imwrite(str(path), rng.integers(0, 255, size=(36, 64, 3), dtype=np.uint8))
        frames.append(RouteFrame(token=f"{route_id}-t{i}", t_s=0.5 * i, speed=8.0 - i, accel=-0.5,
                                 heading_change_deg=0.0, x=float(i * 4), y=0.0, heading=0.0, image=str(path)))
    return RouteInput(route_id=route_id, roadblock_id=f"rb{seed}", split="trainval", log_name="log0",
                      frames=tuple(frames), map=MapContext(intersection="no", lane_count="2", road_type="urban"))


def settings(**kw) -> LabelSettings:
    base = dict(image_width=32, image_height=18, requests_per_minute=6e6, max_concurrency=1, max_retries=2,
                batch_poll_s=7.0)
    return LabelSettings(**{**base, **kw})


def expected(route_id: str) -> list[dict]:
    """The answer ``by_route`` gives each route: distinct per route, so a wrong join shows."""
    k = int(route_id.rsplit("__", 1)[1])
    return [segment(k, k + 1, CONES), segment(k + 3, k + 3, STOP, reasoning="a stop line")]


def by_route(request_json) -> dict:
    route_id, _ = route_id_of(request_json)
    return {"segments": expected(route_id)}


def spans(outcome) -> list[tuple[int, int, str]]:
    return [(s.start_frame, s.end_frame, s.fine_label) for s in outcome.segments]


def want(route_id: str) -> list[tuple[int, int, str]]:
    return [(s["start_frame"], s["end_frame"], "__".join(s[a] for a in ("longitudinal", "lateral", "component",
                                                                        "uncertainty"))) for s in expected(route_id)]


def sync_labeler(api, instructions, max_retries=2, **kw) -> ClaudeLabeler:
    client = make_client(api, max_retries=max_retries)
    assert str(client.base_url).startswith(FAKE_BASE_URL)
    return ClaudeLabeler(settings(**kw), instructions, client=client)


# -- sync: retries and errors ----------------------------------------------------------------------------------------

def test_overloaded_then_rate_limited_is_retried_by_the_sdk(api, instructions, routes):
    api.script([status(529), status(429), answer(expected(routes[0].route_id))])
    seen = []
    [outcome] = sync_labeler(api, instructions).label(routes[:1], Budget(None), on_outcome=seen.append)
    assert outcome.labelled and spans(outcome) == want(routes[0].route_id)
    assert seen == [outcome]
    assert len(api.message_requests) == 3
    assert [r.headers["x-stainless-retry-count"] for r in api.requests] == ["0", "1", "2"]
    # one response, one usage, with the prompt cache's counts
    assert outcome.usage == (Usage(6200, 320, cache_creation_input_tokens=2100, cache_read_input_tokens=0),)
    assert outcome.request_key == request_key(routes[0], settings(), instructions)
    body = api.message_requests[0]
    assert body["temperature"] == 0.0 and body["tool_choice"] == {"type": "tool", "name": "report_segments"}
    assert body["system"][0]["cache_control"] == {"type": "ephemeral"}
    assert body["messages"][0]["content"][2]["type"] == "image"


def test_retries_exhausted_is_a_transient_api_error(api, instructions, routes):
    api.script([status(529)] * 3)
    [outcome] = sync_labeler(api, instructions).label(routes[:1], Budget(None))
    assert outcome.issue_kind == "api_error" and outcome.transient and outcome.segments == ()
    assert "529" in outcome.issue and "overloaded_error" in outcome.issue and "2 retries" in outcome.issue
    assert len(api.message_requests) == 3


def test_connection_failure_is_transient(api, instructions, routes):
    api.script([disconnect()])
    [outcome] = sync_labeler(api, instructions, max_retries=0).label(routes[:1], Budget(None))
    assert outcome.issue_kind == "api_error" and outcome.transient and "APIConnectionError" in outcome.issue


@pytest.mark.parametrize("code", [400, 403, 404, 413])
def test_client_errors_are_not_retried_and_stop_only_their_route(api, instructions, routes, code):
    bad = routes[1].route_id

    def answer_fn(body):
        if route_id_of(body)[0] == bad:
            return status(code, message="messages.0.content.2.image: the image is too large")
        return by_route(body)

    api.answer_fn = answer_fn
    outcomes = {o.route_id: o for o in sync_labeler(api, instructions, max_concurrency=3).label(routes, Budget(None))}
    assert len(api.message_requests) == 3  # the failing route was sent once
    issue = outcomes[bad]
    assert issue.issue_kind == "api_error" and not issue.transient and issue.segments == ()
    assert f"HTTP {code}" in issue.issue and "the image is too large" in issue.issue
    for route in (routes[0], routes[2]):
        assert outcomes[route.route_id].labelled and spans(outcomes[route.route_id]) == want(route.route_id)


def test_authentication_error_stops_the_run(api, instructions, routes):
    api.script([status(401, message="invalid x-api-key")])
    with pytest.raises(CredentialsRejected, match="401 authentication_error: invalid x-api-key"):
        sync_labeler(api, instructions).label(routes, Budget(None))
    assert len(api.message_requests) == 1  # not retried, and no other route sent after it


# -- sync: validation and re-asks ------------------------------------------------------------------------------------

def test_unknown_label_is_reasked_with_the_error_and_fixed(api, instructions, routes):
    wrong = segment(1, 2, CONES)
    wrong["component"] = "traffic_cone"
    api.script([answer([wrong]), answer(expected(routes[0].route_id))])
    [outcome] = sync_labeler(api, instructions).label(routes[:1], Budget(None))
    assert outcome.labelled and spans(outcome) == want(routes[0].route_id)
    assert len(api.message_requests) == 2 and len(outcome.usage) == 2
    first, second = api.message_requests
    assert len(first["messages"]) == 1 and len(second["messages"]) == 3
    assert second["messages"][0] == first["messages"][0]
    assistant, user = second["messages"][1:]
    assert assistant["role"] == "assistant" and assistant["content"][0]["type"] == "tool_use"
    assert assistant["content"][0]["input"] == {"segments": [wrong]}
    [result] = user["content"]
    assert result["type"] == "tool_result" and result["is_error"] is True
    assert result["tool_use_id"] == assistant["content"][0]["id"]
    assert "segments.0.component" in result["content"] and "traffic_cone" in result["content"]


def test_out_of_range_twice_is_invalid_output(api, instructions, routes):
    api.script([answer([segment(2, 99)]), answer([segment(3, 42)])])
    [outcome] = sync_labeler(api, instructions).label(routes[:1], Budget(None))
    assert outcome.issue_kind == "invalid_output" and not outcome.transient and outcome.segments == ()
    assert "2..99" in outcome.issue and "3..42" in outcome.issue and "0..5" in outcome.issue
    assert len(api.message_requests) == 2 and len(outcome.usage) == 2


@pytest.mark.parametrize("first, said, turn", [
    (truncated(), "max_tokens", "text"),
    (truncated({"segments": [{"start_frame": 1}]}), "max_tokens", "tool_result"),
    (refusal(), "refusal", "text"),
    (text_reply("The route has a work zone."), "no report_segments tool call", "text"),
])
def test_incomplete_answers_are_reasked(api, instructions, routes, first, said, turn):
    api.script([first, answer(expected(routes[0].route_id))])
    [outcome] = sync_labeler(api, instructions).label(routes[:1], Budget(None))
    assert outcome.labelled and spans(outcome) == want(routes[0].route_id)
    assert len(api.message_requests) == 2
    user = api.message_requests[1]["messages"][-1]
    assert user["role"] == "user" and user["content"][0]["type"] == turn
    said_text = user["content"][0]["content" if turn == "tool_result" else "text"]
    assert said in said_text


# -- sync: budget and rate limit -------------------------------------------------------------------------------------

def test_budget_stops_sending(api, instructions, routes):
    one = Usage(6200, 320, cache_creation_input_tokens=2100).dollars("claude-sonnet-4-6", batch=False)
    budget = Budget(one * 0.9)  # the first answer spends it
    outcomes = sync_labeler(api, instructions).label(routes, budget)
    assert len(api.message_requests) == 1
    assert budget.spent == pytest.approx(one)
    assert sorted(o.issue_kind or "labelled" for o in outcomes) == ["budget", "budget", "labelled"]
    for o in outcomes:
        if o.issue_kind == "budget":
            assert o.transient and o.segments == () and o.usage == () and "budget" in o.issue


def test_budget_stops_a_reask(api, instructions, routes):
    api.script([answer([segment(0, 99)])])
    [outcome] = sync_labeler(api, instructions).label(routes[:1], Budget(0.001))
    assert outcome.issue_kind == "budget" and outcome.transient and len(outcome.usage) == 1
    assert "re-ask" in outcome.issue and len(api.message_requests) == 1


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0
        self.slept: list[float] = []
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self.t

    def sleep(self, seconds: float) -> None:
        with self._lock:
            self.slept.append(seconds)
            self.t += seconds


def test_rate_limiter_spaces_requests(instructions, routes):
    clock = FakeClock()
    api = FakeMessagesAPI(answer_fn=by_route, clock=clock.now)
    limiter = RateLimiter(30, clock=clock.now, sleep=clock.sleep)  # one request per 2 s
    labeler = ClaudeLabeler(settings(), instructions, client=make_client(api), limiter=limiter)
    assert all(o.labelled for o in labeler.label(routes, Budget(None)))
    assert [r.t for r in api.requests] == [0.0, 2.0, 4.0]


def test_rate_limiter_burst_and_threads():
    clock = FakeClock()
    limiter = RateLimiter(30, burst=2, clock=clock.now, sleep=clock.sleep)
    assert [limiter.reserve() for _ in range(4)] == [0.0, 0.0, 2.0, 4.0]
    # concurrent callers each get their own slot: the waits are distinct multiples of the interval
    limiter = RateLimiter(60, clock=clock.now, sleep=lambda s: None)
    waits: list[float] = []
    threads = [threading.Thread(target=lambda: waits.append(limiter.reserve())) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(waits) == [float(k) for k in range(8)]
    with pytest.raises(ClapError):
        RateLimiter(0)


def test_many_routes_concurrently(api, instructions, tmp_path):
    many = [make_route(tmp_path, f"log1__rb__{k}", seed=k, n=12) for k in range(8)]
    outcomes = sync_labeler(api, instructions, max_concurrency=4).label(many, Budget(None))
    assert sorted(o.route_id for o in outcomes) == sorted(r.route_id for r in many)
    assert all(spans(o) == want(o.route_id) for o in outcomes)
    assert len(api.message_requests) == 8


# -- structured output through output_config -------------------------------------------------------------------------

def test_output_config_parses_the_json_text(api, instructions, routes):
    api.script([text_reply("Here it is: segments"), answer(expected(routes[0].route_id))])
    [outcome] = sync_labeler(api, instructions, structured="output_config").label(routes[:1], Budget(None))
    assert outcome.labelled and spans(outcome) == want(routes[0].route_id)
    first, second = api.message_requests
    assert "tools" not in first and first["output_config"]["format"]["type"] == "json_schema"
    assert "not valid JSON" in second["messages"][-1]["content"][0]["text"]
    assert second["messages"][1] == {"role": "assistant", "content": [{"type": "text", "text": "Here it is: segments"}]}


# -- construction ----------------------------------------------------------------------------------------------------

def test_client_from_the_environment(monkeypatch, tmp_path, instructions):
    for name in ("ANTHROPIC_API_KEY", "ANTHROPIC_AUTH_TOKEN", "ANTHROPIC_PROFILE", "ANTHROPIC_IDENTITY_TOKEN",
                 "ANTHROPIC_IDENTITY_TOKEN_FILE", "ANTHROPIC_FEDERATION_RULE_ID", "ANTHROPIC_ORGANIZATION_ID",
                 "ANTHROPIC_BASE_URL"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.delenv("ANTHROPIC_CONFIG_DIR", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))  # no profile on disk either
    with pytest.raises(ClapError, match="ANTHROPIC_API_KEY"):
        ClaudeLabeler(settings(), instructions)
    monkeypatch.setenv("ANTHROPIC_CONFIG_DIR", str(tmp_path / "no-config"))  # a named config dir without a profile
    with pytest.raises(ClapError, match="Config file not found"):
        BatchLabeler(settings(), instructions)
    monkeypatch.delenv("ANTHROPIC_CONFIG_DIR")
    monkeypatch.setenv("ANTHROPIC_API_KEY", "sk-test")
    monkeypatch.setenv("ANTHROPIC_BASE_URL", "http://gateway.invalid")
    labeler = ClaudeLabeler(settings(max_retries=5, timeout_s=33.0), instructions)
    assert str(labeler.client.base_url).startswith("http://gateway.invalid")
    assert labeler.client.max_retries == 5 and labeler.client.timeout == 33.0
    assert labeler.name == "claude" and labeler.model == "claude-sonnet-4-6"
    labeler.client.close()
    with pytest.raises(ClapError, match="no price"):
        ClaudeLabeler(settings(model="gpt-9"), instructions, client=make_client(FakeMessagesAPI()))


# -- batches ---------------------------------------------------------------------------------------------------------

def batch_labeler(api, instructions, store=None, sleep=None, **kw) -> tuple[BatchLabeler, list[float]]:
    slept: list[float] = []
    max_resubmits = kw.pop("max_resubmits", 2)
    labeler = BatchLabeler(settings(mode="batch", **kw), instructions, client=make_client(api),
                           store=store if store is not None else MemoryBatchStore(),
                           sleep=sleep or slept.append, max_resubmits=max_resubmits)
    return labeler, slept


def test_batch_round_trip_with_an_overloaded_request_resubmitted(api, instructions, routes):
    s = settings(mode="batch")
    cids = [custom_id_for(request_key(r, s, instructions)) for r in routes]
    api.error_in_batch_once([cids[1]], "overloaded_error")
    store = MemoryBatchStore()
    labeler, slept = batch_labeler(api, instructions, store)
    budget = Budget(None)
    seen = []
    outcomes = labeler.label(routes, budget, on_outcome=seen.append)

    assert [len(b["requests"]) for b in api.batch_creates] == [3, 1]
    assert [r["custom_id"] for r in api.batch_creates[0]["requests"]] == cids
    assert api.batch_creates[1]["requests"][0]["custom_id"] == cids[1]
    first = api.batches[f"{api.batch_id_prefix}000001"]
    assert [line["custom_id"] for line in first.results] != cids  # served out of order
    params = api.batch_creates[0]["requests"][0]["params"]
    assert params["temperature"] == 0.0 and params["tool_choice"]["name"] == "report_segments"
    # each batch: in_progress, then ended; one poll interval slept per round
    assert slept == [7.0, 7.0] and all(b.ended for b in api.batches.values())
    assert len(outcomes) == 3 and sorted(seen, key=id) == sorted(outcomes, key=id)
    for route, outcome in zip(routes, outcomes):
        assert outcome.route_id == route.route_id and outcome.batch
        assert outcome.labelled and spans(outcome) == want(route.route_id)
    assert budget.spent == pytest.approx(sum(u.dollars("claude-sonnet-4-6", batch=True)
                                             for o in outcomes for u in o.usage))
    run_key = labeler.run_key(routes)
    assert store.pending(run_key) == [] and set(store.batches[run_key]) == set(api.batches)
    assert api.message_requests == []


def test_batch_reasks_an_invalid_answer_with_its_conversation(api, instructions, routes):
    def answer_fn(body):
        if len(body["messages"]) == 1 and route_id_of(body)[0] == routes[0].route_id:
            return {"segments": [segment(0, 50)]}
        return by_route(body)

    api.answer_fn = answer_fn
    s = settings(mode="batch")
    bad_cid = custom_id_for(request_key(routes[2], s, instructions))
    api.error_in_batch_once([bad_cid], "invalid_request_error")
    labeler, _ = batch_labeler(api, instructions)
    outcomes = {o.route_id: o for o in labeler.label(routes, Budget(None))}
    assert [len(b["requests"]) for b in api.batch_creates] == [3, 1]
    [reask] = api.batch_creates[1]["requests"]
    assert parse_custom_id(reask["custom_id"]) == (request_key(routes[0], s, instructions), True)
    messages = reask["params"]["messages"]
    assert len(messages) == 3 and messages[2]["content"][0]["is_error"] is True
    assert "0..50" in messages[2]["content"][0]["content"]
    assert outcomes[routes[0].route_id].labelled and len(outcomes[routes[0].route_id].usage) == 2
    failed = outcomes[routes[2].route_id]
    assert failed.issue_kind == "api_error" and not failed.transient and "invalid_request_error" in failed.issue
    assert outcomes[routes[1].route_id].labelled


def test_batch_expired_requests_are_resubmitted_a_bounded_number_of_times(api, instructions, routes):
    s = settings(mode="batch")
    cid = custom_id_for(request_key(routes[0], s, instructions))
    api.error_in_batch_once([cid], "expired")
    api.error_in_batch_once([cid], "canceled")  # in the second batch too: no third round
    labeler, _ = batch_labeler(api, instructions, max_resubmits=1)
    outcomes = {o.route_id: o for o in labeler.label(routes, Budget(None))}
    assert [len(b["requests"]) for b in api.batch_creates] == [3, 1]
    failed = outcomes[routes[0].route_id]
    assert failed.issue_kind == "api_error" and failed.transient and "canceled" in failed.issue
    assert outcomes[routes[1].route_id].labelled and outcomes[routes[2].route_id].labelled


class Crash(Exception):
    pass


def test_batch_resumes_after_a_crash_between_create_and_poll(api, instructions, routes):
    store = MemoryBatchStore()

    def crash(seconds):
        raise Crash

    first, _ = batch_labeler(api, instructions, store, sleep=crash)
    with pytest.raises(Crash):
        first.label(routes, Budget(None))
    run_key = first.run_key(routes)
    assert run_key == run_key_for(reversed([request_key(r, first.settings, instructions) for r in routes]))
    assert store.pending(run_key) == list(api.batches) and len(api.batch_creates) == 1

    second, slept = batch_labeler(api, instructions, store)
    outcomes = second.label(list(reversed(routes)), Budget(None))
    assert len(api.batch_creates) == 1  # collected, not created again
    assert sorted(o.route_id for o in outcomes) == sorted(r.route_id for r in routes)
    assert all(o.labelled and spans(o) == want(o.route_id) and o.batch for o in outcomes)
    assert store.pending(run_key) == [] and slept == []  # the batch had ended meanwhile


def test_batch_chunks_under_the_byte_and_request_limits(api, instructions, routes):
    s = settings(mode="batch")
    sizes = [request_bytes({"custom_id": custom_id_for(request_key(r, s, instructions)),
                            "params": {**request_params(r, s, instructions), "temperature": 0.0}}) for r in routes]
    labeler, _ = batch_labeler(api, instructions, batch_max_bytes=int(max(sizes) * 1.5) + 64)
    assert all(o.labelled for o in labeler.label(routes, Budget(None)))
    assert [len(b["requests"]) for b in api.batch_creates] == [1, 1, 1]
    # the limit is on the body the SDK sends
    body_sizes = [len(json.dumps(b, separators=(",", ":"), ensure_ascii=False).encode()) for b in api.batch_creates]
    assert max(body_sizes) <= int(max(sizes) * 1.5) + 64

    api2 = FakeMessagesAPI(answer_fn=by_route)
    labeler, _ = batch_labeler(api2, instructions, batch_max_requests=2)
    assert all(o.labelled for o in labeler.label(routes, Budget(None)))
    assert [len(b["requests"]) for b in api2.batch_creates] == [2, 1]

    api3 = FakeMessagesAPI(answer_fn=by_route)
    labeler, _ = batch_labeler(api3, instructions, batch_max_bytes=100)
    outcomes = labeler.label(routes, Budget(None))
    assert api3.batch_creates == [] and all(o.issue_kind == "api_error" and "batch_max_bytes" in o.issue
                                            for o in outcomes)


def test_batch_output_config_and_budget(api, instructions, routes):
    labeler, _ = batch_labeler(api, instructions, structured="output_config")
    [outcome] = labeler.label(routes[:1], Budget(None))
    assert outcome.labelled and spans(outcome) == want(routes[0].route_id)
    assert "output_config" in api.batch_creates[0]["requests"][0]["params"]
    spent = Budget(0.0)
    outcomes = labeler.label(routes, spent)
    assert len(api.batch_creates) == 1 and all(o.issue_kind == "budget" and o.transient for o in outcomes)


def test_batch_create_rejected(api, instructions, routes):
    api.script_creates([status(401, message="invalid x-api-key"), status(413, message="Request exceeds the maximum "
                                                                         "size"), status(529), status(529)])
    labeler, _ = batch_labeler(api, instructions)
    with pytest.raises(CredentialsRejected, match="invalid x-api-key"):
        labeler.label(routes, Budget(None))
    outcomes = labeler.label(routes, Budget(None))
    assert len(api.requests) == 2 and api.batches == {}  # neither retried
    assert all(o.issue_kind == "api_error" and not o.transient and "413" in o.issue for o in outcomes)
    # an overloaded create is the SDK's to retry (max_retries=2: the third try is answered)
    outcomes = labeler.label(routes, Budget(None))
    assert len(api.batch_creates) == 5 and len(api.batches) == 1
    assert all(o.labelled for o in outcomes)
    api.script_creates([status(529)] * 3)
    outcomes = labeler.label(routes, Budget(None))
    assert len(api.batch_creates) == 8 and len(api.batches) == 1
    assert all(o.issue_kind == "api_error" and o.transient and "batch not created" in o.issue for o in outcomes)
    with pytest.raises(ClapError, match="given twice"):
        labeler.label([routes[0], routes[0]], Budget(None))


def test_custom_ids_follow_the_api_rule():
    key = "0123456789abcdef0123456789abcdef"
    for reask in (False, True):
        cid = custom_id_for(key, reask)
        assert 1 <= len(cid) <= 64 and parse_custom_id(cid) == (key, reask)
    assert parse_custom_id("someone-else") is None
    with pytest.raises(ClapError):
        custom_id_for("x" * 70)
    with pytest.raises(ClapError):
        custom_id_for("a key")


# -- the oracle answerer ---------------------------------------------------------------------------------------------

def test_oracle_answerer_noise_free_is_the_truth(api, instructions, tmp_path):
    route = make_route(tmp_path, "log2__rb__0", seed=0, n=12)
    truth = [(False, None)] * 2 + [(True, CONES)] * 3 + [(True, STOP)] * 2 + [(False, None)] * 3 + \
        [(True, None)] * 2
    exact = OracleAnswerer({route.route_id: truth}, p_shift=0, p_drop=0, p_spurious=0)
    assert exact.truth(route.route_id) == [(2, 4, CONES), (5, 6, STOP), (10, 11, exact.default_label)]
    api.answer_fn = exact
    [outcome] = sync_labeler(api, instructions).label([route], Budget(None))
    assert spans(outcome) == exact.truth(route.route_id)


def test_oracle_answerer_noise_is_seeded_and_valid(instructions):
    from clap.labeling.segments import parse_segments

    rng = np.random.default_rng(0)
    frames = {}
    for k in range(200):
        c = rng.random(14) < 0.4
        frames[f"r{k}"] = [(bool(x), CONES if x else None) for x in c]
    noisy = OracleAnswerer(frames, seed=3)
    again = OracleAnswerer(frames, seed=3)
    other = OracleAnswerer(frames, seed=4)
    answers = {r: noisy.segments_for(r) for r in frames}
    assert answers == {r: again.segments_for(r) for r in frames}
    assert answers != {r: other.segments_for(r) for r in frames}
    for r, segs in answers.items():
        parse_segments({"segments": segs}, 14, instructions.taxonomy)  # never an invalid answer
    exact = OracleAnswerer(frames, p_shift=0, p_drop=0, p_spurious=0)
    changed = sum(answers[r] != exact.segments_for(r) for r in frames)
    assert 0.2 * len(frames) < changed < 0.9 * len(frames)
    with pytest.raises(ValueError):
        OracleAnswerer(frames, p_drop=1.5)
