"""What labeling may spend and that it never pays twice, through the real SDK over the fake Messages API: a batch
run reserves each request's estimate against its budget and settles on the real usage; a sync run's overshoot is
bounded by its concurrency; a batch whose create returned but whose id was never recorded is found through the
batch list and adopted, never created again; a create is never retried where it may have made the batch."""

from __future__ import annotations

import socket
import threading
from datetime import datetime, timedelta, timezone

import anthropic
import httpx2
import pytest

from clap.labeling.base import Budget, MemoryBatchStore
from clap.labeling.batch import BatchLabeler, custom_id_for
from clap.labeling.claude import ClaudeLabeler
from clap.labeling.cost import Usage
from tests.fakes.messages_api import FAKE_BASE_URL, FakeMessagesAPI, answer, disconnect, make_client, route_id_of
from clap.labeling.plan import estimate_request
from clap.labeling.request import LabelingInstructions, request_key
from clap.labeling.taxonomy import load_taxonomy, instructions_hash, system_text
from tests.labeling.test_labeling_claude import make_route, settings

MODEL = "claude-sonnet-4-6"


@pytest.fixture(autouse=True)
def no_sockets(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("a labeling test tried to open a network connection")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


@pytest.fixture(scope="module")
def instructions() -> LabelingInstructions:
    taxonomy = load_taxonomy()
    return LabelingInstructions(system_text(), taxonomy, instructions_hash(taxonomy))


@pytest.fixture(scope="module")
def routes(tmp_path_factory):
    root = tmp_path_factory.mktemp("budget-frames")
    return [make_route(root, f"log0__rb{k}__{k}", seed=k) for k in range(20)]


def empty(body) -> dict:
    return {"segments": []}


def batch_labeler(api, instructions, store=None, client=None, **kw) -> BatchLabeler:
    return BatchLabeler(settings(mode="batch", **kw), instructions, client=client or make_client(api),
                        store=store if store is not None else MemoryBatchStore(), sleep=lambda s: None)


def estimate_usage(routes, instructions, s, output_scale: float = 1.0):
    """An answer_fn whose usage is what the dry run estimates for the route (output tokens scaled), the prefix
    written by the first answer and read by the rest, as the estimate assumes."""
    by_id = {r.route_id: r for r in routes}
    first = {"done": False}
    lock = threading.Lock()

    def answer_fn(body):
        e = estimate_request(by_id[route_id_of(body)[0]], instructions, s)
        with lock:
            write, first["done"] = not first["done"], True
        return answer([], usage={"input_tokens": e.route_tokens, "output_tokens": round(e.output_tokens * output_scale),
                                 "cache_creation_input_tokens": e.prefix_tokens if write else 0,
                                 "cache_read_input_tokens": 0 if write else e.prefix_tokens})

    return answer_fn


def estimates(routes, instructions, s) -> list[float]:
    """Each request's reservation, as the labeler makes it (the first one writes the prompt cache)."""
    from clap.labeling.plan import estimate_dollars

    return [estimate_dollars(r, instructions, s, first=(i == 0)) for i, r in enumerate(routes)]


def spent_by(outcomes) -> float:
    return sum(u.dollars(MODEL, batch=True) for o in outcomes for u in o.usage)


# -- batch: reservations --------------------------------------------------------------------------------------------

def test_a_tiny_batch_budget_submits_nothing(instructions, routes):
    api = FakeMessagesAPI(answer_fn=empty)
    budget = Budget(0.000001)
    outcomes = batch_labeler(api, instructions).label(routes, budget)
    assert api.batch_creates == [] and budget.spent == 0.0 and budget.reserved == 0.0
    assert len(outcomes) == 20 and all(o.issue_kind == "budget" and o.transient for o in outcomes)


def test_a_batch_stops_within_one_request_of_the_budget_and_settles_on_the_real_usage(instructions, routes):
    s = settings(mode="batch")
    ests = estimates(routes, instructions, s)
    limit = sum(ests[:6]) + 0.5 * ests[6]  # room for six requests and half of the seventh
    # the answers are shorter than estimated: what is spent is what they cost, not what was reserved
    api = FakeMessagesAPI(answer_fn=estimate_usage(routes, instructions, s, output_scale=0.5))
    budget = Budget(limit)
    outcomes = batch_labeler(api, instructions).label(routes, budget)

    [create] = api.batch_creates
    assert [r["custom_id"] for r in create["requests"]] == [custom_id_for(request_key(r, s, instructions))
                                                            for r in routes[:6]]
    assert limit - sum(ests[:6]) < ests[6]  # stopped within one request of the limit
    labelled = [o for o in outcomes if o.labelled]
    assert [o.route_id for o in labelled] == [r.route_id for r in routes[:6]]
    assert all(o.issue_kind == "budget" for o in outcomes if not o.labelled) and len(outcomes) == 20
    assert budget.reserved == pytest.approx(0.0, abs=1e-12)
    assert budget.spent == pytest.approx(spent_by(outcomes)) and budget.spent < 0.9 * sum(ests[:6]) <= limit


def test_an_errored_batch_request_releases_its_reservation_for_its_resubmission(instructions, routes):
    s = settings(mode="batch")
    three = routes[:3]
    ests = estimates(three, instructions, s)
    api = FakeMessagesAPI(answer_fn=estimate_usage(three, instructions, s))
    api.error_in_batch_once([custom_id_for(request_key(three[1], s, instructions))], "overloaded_error")
    budget = Budget(sum(ests) * 1.01)  # no room for a second reservation of route 1 unless the first is released
    outcomes = batch_labeler(api, instructions).label(three, budget)
    assert [len(b["requests"]) for b in api.batch_creates] == [3, 1]
    assert all(o.labelled for o in outcomes) and budget.reserved == pytest.approx(0.0, abs=1e-12)
    assert budget.spent == pytest.approx(spent_by(outcomes)) and budget.spent <= budget.limit


# -- sync: the overshoot --------------------------------------------------------------------------------------------

def test_sync_overshoot_is_at_most_the_concurrency_times_the_largest_request(instructions, routes):
    concurrency = 4
    barrier = threading.Barrier(concurrency, timeout=30)

    def together(body):  # the first four requests are in flight at once, the worst case for the budget
        if len(api.message_requests) <= concurrency:
            barrier.wait()
        return {"segments": []}

    api = FakeMessagesAPI(answer_fn=together)
    labeler = ClaudeLabeler(settings(max_concurrency=concurrency), instructions, client=make_client(api))
    one = Usage(6200, 320, cache_read_input_tokens=2100).dollars(MODEL, batch=False)
    largest = Usage(6200, 320, cache_creation_input_tokens=2100).dollars(MODEL, batch=False)
    budget = Budget(0.5 * one)
    outcomes = labeler.label(routes[:12], budget)
    assert len(api.message_requests) == concurrency  # each checked the budget before any answer came back
    assert sum(o.labelled for o in outcomes) == concurrency and sum(o.issue_kind == "budget" for o in outcomes) == 8
    overshoot = budget.spent - budget.limit
    assert (concurrency - 1) * one < overshoot < concurrency * largest  # the bound holds, and is nearly reached


# -- batch: exactly once when a kill comes between create and record -------------------------------------------------

class Killed(Exception):
    pass


class KilledAfterCreate(MemoryBatchStore):
    """The process dies right after batches.create returned, before the batch id is recorded."""

    def __init__(self) -> None:
        super().__init__()
        self.kill = True

    def submitted(self, run_key, batch_id, custom_ids, intent_id=None) -> None:
        if self.kill:
            self.kill = False
            raise Killed
        super().submitted(run_key, batch_id, custom_ids, intent_id)


def test_a_batch_whose_id_was_never_recorded_is_found_and_adopted_not_created_again(instructions, routes):
    api = FakeMessagesAPI(answer_fn=empty)
    store = KilledAfterCreate()
    four = routes[:4]
    with pytest.raises(Killed):
        batch_labeler(api, instructions, store).label(four, Budget(None))
    run_key = batch_labeler(api, instructions).run_key(four)
    [intent] = store.open_intents(run_key)
    assert len(intent.custom_ids) == 4 and store.pending(run_key) == [] and len(api.batches) == 1
    # another client of the account makes a batch of as many requests meanwhile: the same count, other ids
    other = make_client(api).messages.batches.create(requests=[
        {"custom_id": f"other-{k}", "params": api.batch_creates[0]["requests"][k]["params"]} for k in range(4)])

    outcomes = batch_labeler(api, instructions, store).label(four, Budget(None))
    assert len(api.batches) == 2 and len(api.batch_creates) == 2  # the decoy, and ours once
    assert api.batch_lists >= 1 and all(o.labelled for o in outcomes) and len(outcomes) == 4
    adopted = list(store.batches[run_key])
    assert adopted == [f"{api.batch_id_prefix}000001"] and other.id not in adopted
    assert store.open_intents(run_key) == [] and store.pending(run_key) == []


def test_an_intent_whose_create_got_no_answer_is_looked_for_then_sent_once(instructions, routes):
    api = FakeMessagesAPI(answer_fn=empty)
    api.script_creates([disconnect()])  # the connection drops before the API saw the create
    store = MemoryBatchStore()
    two = routes[:2]
    first = batch_labeler(api, instructions, store).label(two, Budget(None))
    assert all(o.issue_kind == "api_error" and o.transient and "batch not created" in o.issue for o in first)
    run_key = batch_labeler(api, instructions).run_key(two)
    assert len(store.open_intents(run_key)) == 1 and api.batches == {}  # not retried: it may have made one

    [intent] = store.open_intents(run_key)
    # a call that only collects for that run (no routes of its own to send) leaves the intent to the one that sends
    assert batch_labeler(api, instructions, store).label([], Budget(None), run_key=run_key) == []
    assert store.open_intents(run_key) == [intent]
    again = batch_labeler(api, instructions, store).label(list(reversed(two)), Budget(None))
    # each call that found the intent open looked for its batch once (a list is free; a create is paid)
    assert all(o.labelled for o in again) and len(api.batches) == 1 and api.batch_lists == 2
    assert store.open_intents(run_key) == []
    # sent under the intent it had: the store holds what one unbroken run records (an intent, then its batch)
    assert list(store.intents[run_key]) == [intent.intent_id] and intent.intent_id in store.resolved


def test_a_create_whose_answer_is_lost_is_not_sent_again_by_the_sdk(instructions, routes):
    """The SDK retries a timed-out POST; a batch create so retried after the API made the batch would be made
    (and billed) twice. Here the first create's answer is lost after the fake made the batch."""
    api = FakeMessagesAPI(answer_fn=empty)
    lost = {"left": 1}

    def handler(request: httpx2.Request) -> httpx2.Response:
        response = api(request)
        if request.method == "POST" and request.url.path == "/v1/messages/batches" and lost["left"]:
            lost["left"] -= 1
            raise httpx2.ReadTimeout("fake: the answer to the create was lost", request=request)
        return response

    client = anthropic.Anthropic(api_key="test", base_url=FAKE_BASE_URL, max_retries=2,
                                 http_client=httpx2.Client(transport=httpx2.MockTransport(handler)))
    store = MemoryBatchStore()
    two = routes[:2]
    first = batch_labeler(api, instructions, store, client=client).label(two, Budget(None))
    assert len(api.batches) == 1 and all(o.transient for o in first)
    again = batch_labeler(api, instructions, store, client=client).label(two, Budget(None))
    assert len(api.batches) == 1 and len(api.batch_creates) == 1 and all(o.labelled for o in again)


def test_an_intent_before_the_skew_window_or_of_another_size_adopts_nothing(instructions, routes):
    from clap.labeling.base import BatchIntent

    api = FakeMessagesAPI(answer_fn=empty, now=lambda: datetime(2026, 1, 1, tzinfo=timezone.utc))
    made = make_client(api).messages.batches.create(requests=[
        {"custom_id": "clap-x-a", "params": {"model": MODEL, "max_tokens": 10, "messages": []}}])
    labeler = batch_labeler(api, instructions)
    late = BatchIntent("i1", ("clap-x-a",), datetime(2026, 1, 1, 1, tzinfo=timezone.utc))  # an hour after it
    assert labeler._find_batch(late, set()) is None
    bigger = BatchIntent("i2", ("clap-x-a", "clap-y-a"), datetime(2026, 1, 1, tzinfo=timezone.utc))
    assert labeler._find_batch(bigger, set()) is None
    right = BatchIntent("i3", ("clap-x-a",), datetime(2026, 1, 1, tzinfo=timezone.utc) - timedelta(minutes=1))
    assert labeler._find_batch(right, set()) == made.id and labeler._find_batch(right, {made.id}) is None


def test_the_fake_lists_batches_newest_first_in_the_sdks_pages():
    clock = {"t": datetime(2026, 1, 1, tzinfo=timezone.utc)}

    def now():
        clock["t"] += timedelta(seconds=1)
        return clock["t"]

    api = FakeMessagesAPI(answer_fn=empty, now=now)
    client = make_client(api)
    made = [client.messages.batches.create(requests=[
        {"custom_id": f"r{k}", "params": {"model": MODEL, "max_tokens": 10, "messages": []}}]).id for k in range(5)]
    listed = list(client.messages.batches.list(limit=2))  # the SDK follows after_id page by page
    assert [b.id for b in listed] == made[::-1] and api.batch_lists == 3
    assert all(a.created_at > b.created_at for a, b in zip(listed, listed[1:]))
    page = client.messages.batches.list(limit=2, before_id=made[1])
    assert [b.id for b in page.data] == [made[3], made[2]] and page.has_more
    with pytest.raises(anthropic.BadRequestError):
        client.messages.batches.list(limit=0)
