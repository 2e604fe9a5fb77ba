"""The vehicle's client against a real server: a pair fetched once and revalidated by ETag, a roadblock without
one, another backbone's pair, damaged bytes and an unreachable service all leave the bare planner driving."""

from __future__ import annotations

import httpx

from clap.promote.registry import Pair
from clap.prompting.prompt_set import prompts_from_bytes
from clap.v2x.client import V2XClient
from clap.v2x.service import build_app
from tests.fixtures.v2x_registry import BACKBONE, OTHER, decide
from tests.fixtures.v2x_server import free_port, serving


def _app(service):
    return build_app(service["catalog"], service["strategy"], service["store"], service["inbox"])


def test_a_pair_is_fetched_once_then_revalidated_and_a_rollback_is_never_applied_from_the_cache(service, tmp_path):
    token = service["tokens"]["prompts:read"]
    with serving(_app(service)) as url, V2XClient(url, token, BACKBONE, tmp_path / "cache") as vehicle:
        first = vehicle.fetch(service["first"])
        assert first.reason == "" and not first.pair.revalidated and first.pair.layer == 1
        pset = prompts_from_bytes(first.pair.data, first.pair.method)
        assert pset.method == "clap" and float(pset.prompts[0].flatten()[0]) == 1.0
        again = vehicle.fetch(service["first"])
        assert again.pair.revalidated and again.pair.data == first.pair.data and again.pair.etag == first.pair.etag
        # a fresh client (the vehicle restarted) revalidates from its disk cache
        with V2XClient(url, token, BACKBONE, tmp_path / "cache") as restarted:
            assert restarted.fetch(service["first"]).pair.revalidated
        assert vehicle.fetch(service["second"]) .reason == "other-backbone"
        assert vehicle.fetch("no-such-roadblock").reason == "frozen"
        decide(service["catalog"], service["first"], Pair(), service["pair"], action="rollback", outcome="rolled_back")
        assert vehicle.fetch(service["first"]).reason == "frozen" and vehicle.cached(service["first"]) is None
    # offline: the bare planner drives, whatever the cache holds
    with V2XClient(f"http://127.0.0.1:{free_port()}", token, BACKBONE, tmp_path / "cache", timeout_s=0.5) as offline:
        assert offline.fetch(service["first"]).reason == "unreachable"
        assert offline.lookup(0.0, 0.0, 0.0) is None


def test_damaged_bytes_and_a_refused_token_leave_the_bare_planner_driving(service, tmp_path):
    def tamper(request: httpx.Request) -> httpx.Response:
        return httpx.Response(200, content=b"not the pair", headers={"etag": '"' + "0" * 64 + '"',
                                                                     "x-clap-method": "clap", "x-clap-layer": "1",
                                                                     "x-clap-version": "0"})

    with V2XClient("http://service", "t", BACKBONE, transport=httpx.MockTransport(tamper)) as vehicle:
        assert vehicle.fetch(service["first"]).reason == "damaged"
    with serving(_app(service)) as url:
        with V2XClient(url, service["tokens"]["traces:write"], BACKBONE) as vehicle:
            assert vehicle.fetch(service["first"]).reason == "refused-403"
        with V2XClient(url, service["tokens"]["prompts:read"], OTHER) as other:
            assert other.fetch(service["second"]).pair is not None  # the pair trained for its backbone


def test_a_damaged_disk_cache_is_fetched_again(service, tmp_path):
    token = service["tokens"]["prompts:read"]
    with serving(_app(service)) as url:
        with V2XClient(url, token, BACKBONE, tmp_path / "cache") as vehicle:
            assert vehicle.fetch(service["first"]).pair is not None
        [meta] = (tmp_path / "cache").glob("*.json")
        for damaged in ("{\"roadblock_id\": ", "[1, 2]", '{"roadblock_id": "%s"}' % service["first"]):
            meta.write_text(damaged)
            with V2XClient(url, token, BACKBONE, tmp_path / "cache") as restarted:
                assert restarted.cached(service["first"]) is None
                outcome = restarted.fetch(service["first"])
                assert outcome.pair is not None and not outcome.pair.revalidated  # a 200, the cache written again
