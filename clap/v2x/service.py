"""The V2X service: the ASGI app vehicles reach, one more front door over the catalog.

- ``GET /v1/lookup?x=&y=&heading=``: the roadblock at a global pose, by the same strategy ingestion assigns frames
  with (a geofence's STRtree, or the trace-cluster model, which reads the heading); 404 off the map.
- ``GET /v1/roadblocks/{id}/prompt?backbone=HASH``: the roadblock's current pair as safetensors bytes, its
  registry version, backbone, method, layer and times in ``X-Clap-*`` headers and its content hash as the ETag
  (304 when ``If-None-Match`` names it); 404 where the roadblock runs the frozen planner, 409 where its pairs were
  trained for other backbones.
- ``POST /v1/traces``: one NAVSIM log as a tar archive into the inbox (clap.v2x.uploads), 201 or the reader's
  reason with a 4xx.
- ``GET /healthz`` (no token) and ``GET /metrics`` (Prometheus text; the ``admin`` scope).

Every /v1 route needs a bearer token with its scope (401 without or with a bad one, 403 without the scope), within
its token's rate (429 with Retry-After). Each refusal is one log line naming the token's id, never the token.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import math
import multiprocessing
import os
import re
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Histogram,
    generate_latest,
)

from clap.catalog import Catalog
from clap.navsim.roadblocks import RoadblockStrategy
from clap.v2x.current import CurrentPrompts
from clap.v2x.tokens import TokenRecord, TokenStore, token_id_of
from clap.v2x.uploads import AcceptedUpload, UploadRefused, UploadSettings, accept_upload, sweep_staging

log = logging.getLogger("clap.v2x")
ROADBLOCK_ID = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.:|-]{0,255}$")
BACKBONE_HASH = re.compile(r"^[0-9a-f]{8,64}$")
MEDIA_TYPE = "application/vnd.clap.prompt+safetensors"


@dataclass(frozen=True, slots=True)
class ServiceSettings:
    requests_per_s: float = 200.0  # each token's sustained rate ...
    burst: int = 400  # ... and how far above it a token may go at once
    max_upload_bytes: int = 64 << 20  # a request body; an upload's unpacked size is capped apart (UploadSettings)
    registry_poll_s: float = 1.0  # an object-store registry is asked for its version at most this often
    upload: UploadSettings = field(default_factory=UploadSettings)
    # processes that check uploads (0: a thread of the worker). Checking a log holds the GIL for tens of ms (the
    # unpickler, every frame's checks); in a thread it stalls every lookup and fetch the worker answers meanwhile
    # (docs/benchmarks.md: p99 59 ms against 15 ms without uploads at 3,300 requests/s); `clap v2x serve` uses one
    upload_processes: int = 0


class TokenBuckets:
    """A token bucket per key: ``rate`` a second, ``burst`` at most."""

    def __init__(self, rate: float, burst: int) -> None:
        self.rate, self.burst = rate, burst
        self._buckets: dict[str, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def take(self, key: str) -> float:
        """0 when the request may go, else the seconds until it could."""
        now = time.monotonic()
        with self._lock:
            level, then = self._buckets.get(key, (float(self.burst), now))
            level = min(float(self.burst), level + (now - then) * self.rate)
            if level >= 1.0:
                self._buckets[key] = (level - 1.0, now)
                return 0.0
            self._buckets[key] = (level, now)
            return (1.0 - level) / self.rate


class Refusal(Exception):
    """A 4xx answer; ``quiet`` ones (no pair for this roadblock or backbone, nothing at this pose) are answers a
    vehicle expects every day, not refusals worth a log line."""

    def __init__(self, status: int, detail: str, headers: dict[str, str] | None = None, quiet: bool = False) -> None:
        super().__init__(detail)
        self.status, self.detail, self.headers, self.quiet = status, detail, headers or {}, quiet


def _checker_started(parent: int) -> None:
    os.nice(10)
    # a worker killed outright (SIGKILL, the OOM killer) never shuts its pool down: its checkers leave with it
    # instead of waiting on their queue for ever. The worker's pid comes from the worker: read here, after the
    # spawn's imports, it would already be init's if the worker died meanwhile
    if os.getppid() != parent:
        os._exit(0)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch, name="clap-v2x-parent-watch", daemon=True).start()


_FATAL_TWICE = "this upload stopped the upload checker twice; it is not checked again"


def _checker_ready() -> bool:
    return True


def build_app(catalog: Catalog, strategy: RoadblockStrategy, tokens: TokenStore, inbox: str | Path | None = None,
              settings: ServiceSettings = ServiceSettings(),
              check_upload: Callable[[bytes, str, UploadSettings], AcceptedUpload] = accept_upload) -> FastAPI:
    """The service over ``catalog``'s registry, ``strategy``'s map and ``tokens``; ``inbox``: where accepted traces
    go (None: the service takes none); ``check_upload``: what checks and stores an upload (a module-level function:
    it is sent to the checking processes by name)."""
    current = CurrentPrompts(catalog, poll_s=settings.registry_poll_s)
    limiter = TokenBuckets(settings.requests_per_s, settings.burst)
    metrics = CollectorRegistry()
    requests = Counter("clap_v2x_requests", "Requests by endpoint and status", ["endpoint", "status"],
                       registry=metrics)
    latency = Histogram("clap_v2x_request_seconds", "Time to answer, by endpoint", ["endpoint"], registry=metrics,
                        buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0))
    pool: list[ProcessPoolExecutor] = []
    # uploads whose check a checker died in, by their SHA-256: one death may be the machine's (the OOM killer taking
    # the largest process), a second is the upload's, and it is not checked again
    fatal: dict[str, int] = {}

    def new_checkers() -> ProcessPoolExecutor:
        return ProcessPoolExecutor(settings.upload_processes, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_checker_started, initargs=(os.getpid(),))

    @asynccontextmanager
    async def lifespan(_app):
        # the checkers start with the worker (in the process that serves, not in the parent that read the settings)
        # and are warmed before the first request, so no request waits for an interpreter to start; spawned, not
        # forked (a fork of a process with threads may inherit a held lock), and niced: a lookup outranks a check
        try:
            if inbox is not None:
                await run_in_threadpool(sweep_staging, inbox)  # what a killed predecessor left
            if settings.upload_processes and inbox is not None:
                pool.append(new_checkers())
                await asyncio.gather(*(asyncio.get_running_loop().run_in_executor(pool[0], _checker_ready)
                                       for _ in range(settings.upload_processes)))
            yield
        finally:
            for executor in pool:
                executor.shutdown(wait=True, cancel_futures=True)
            pool.clear()  # a lifespan run again (a test client entered twice) starts its own

    app = FastAPI(title="clap V2X", docs_url=None, redoc_url=None, openapi_url=None, lifespan=lifespan)

    def authorise(request: Request, scope: str) -> TokenRecord:
        header = request.headers.get("authorization", "")
        presented = header[7:].strip() if header[:7].lower() == "bearer " else ""
        record = tokens.verify(presented) if presented else None
        if record is None:
            why = "no bearer token" if not presented else f"token {token_id_of(presented) or '(malformed)'} is " \
                                                          "unknown, revoked or wrong"
            raise Refusal(401, why, {"WWW-Authenticate": 'Bearer realm="clap-v2x"'})
        wait = limiter.take(record.token_id)
        if wait > 0:
            raise Refusal(429, f"token {record.token_id} is over {settings.requests_per_s:g} requests/s",
                          {"Retry-After": str(max(1, math.ceil(wait)))})
        if scope not in record.scopes and "admin" not in record.scopes:
            raise Refusal(403, f"token {record.token_id} lacks the scope {scope}")
        return record

    app.add_middleware(_Measure, requests=requests, latency=latency)

    @app.exception_handler(Refusal)
    async def refused(request: Request, refusal: Refusal):
        if not refusal.quiet:
            route = request.scope.get("route")
            log.warning("refused %d %s %s: %s", refusal.status, request.method,
                        getattr(route, "path", request.url.path), refusal.detail)
        return JSONResponse({"detail": refusal.detail}, refusal.status, headers=refusal.headers)

    @app.get("/healthz")
    async def healthz():
        return {"status": "ok", "registry_version": current.refresh().table_version}

    @app.get("/metrics")
    async def metrics_text(request: Request):
        authorise(request, "admin")
        return Response(generate_latest(metrics), media_type=CONTENT_TYPE_LATEST)

    @app.get("/v1/lookup")
    async def lookup(request: Request, x: str = "", y: str = "", heading: str = "0"):
        authorise(request, "prompts:read")
        try:
            px, py, ph = float(x), float(y), float(heading)
        except ValueError:
            raise Refusal(400, "x, y and heading must be numbers (global metres and radians)") from None
        if not all(map(math.isfinite, (px, py, ph))):
            raise Refusal(400, "x, y and heading must be finite")
        [found] = strategy.assign(np.array([[px, py]]), [[]], heading=np.array([ph]))
        if found is None:
            raise Refusal(404, f"no roadblock at ({px:.1f}, {py:.1f})", quiet=True)
        return {"roadblock_id": found}

    @app.get("/v1/roadblocks/{roadblock_id}/prompt")
    async def prompt(request: Request, roadblock_id: str, backbone: str = ""):
        authorise(request, "prompts:read")
        if not ROADBLOCK_ID.match(roadblock_id):
            raise Refusal(400, "a roadblock id is 1-256 letters, digits and _ . : | - (no path)")
        if not BACKBONE_HASH.match(backbone):
            raise Refusal(400, "backbone= must be the hex hash of the planner the vehicle runs")
        pair, others = current.pair(roadblock_id, backbone)
        if pair is None:
            if others:
                raise Refusal(409, f"roadblock {roadblock_id}'s pairs were trained for backbone(s) "
                                   f"{', '.join(sorted(others))}, not {backbone}: run the frozen planner", quiet=True)
            raise Refusal(404, f"roadblock {roadblock_id} runs the frozen planner", quiet=True)
        headers = {"ETag": pair.etag, "Cache-Control": "no-cache", "X-Clap-Roadblock": roadblock_id,
                   "X-Clap-Backbone": pair.backbone_hash, "X-Clap-Method": pair.method,
                   "X-Clap-Layer": str(pair.layer), "X-Clap-Version": str(pair.version),
                   "X-Clap-Promoted-At": pair.promoted_at}
        if pair.seed is not None:
            headers["X-Clap-Seed"] = str(pair.seed)
        if pair.train_seconds is not None:
            headers["X-Clap-Train-Seconds"] = f"{pair.train_seconds:.3f}"
        if pair.etag in [t.strip() for t in request.headers.get("if-none-match", "").split(",")]:
            return Response(status_code=304, headers=headers)
        return Response(current.file(pair), media_type=MEDIA_TYPE, headers=headers)

    @app.post("/v1/traces", status_code=201)
    async def traces(request: Request):
        authorise(request, "traces:write")
        if inbox is None:
            raise Refusal(404, "this service takes no traces (it was started without an inbox)")
        declared = request.headers.get("content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > settings.max_upload_bytes):
            raise Refusal(413, f"an upload is at most {settings.max_upload_bytes:,} bytes")
        body = bytearray()
        async for chunk in request.stream():
            body += chunk
            if len(body) > settings.max_upload_bytes:
                raise Refusal(413, f"an upload is at most {settings.max_upload_bytes:,} bytes")
        try:
            if pool:
                digest = hashlib.sha256(body).hexdigest()
                if fatal.get(digest, 0) >= 2:
                    raise Refusal(422, _FATAL_TWICE)
                checkers = pool[0]
                try:
                    accepted = await asyncio.get_running_loop().run_in_executor(
                        checkers, check_upload, bytes(body), str(inbox), settings.upload)
                except BrokenProcessPool:
                    # a checker died mid-check (the OOM killer, a crash in a C extension): the pool is of no more use;
                    # the next upload gets a fresh one, and this one nothing in the inbox (the check renames last)
                    if pool[0] is checkers:
                        pool[0] = new_checkers()
                        pool[0].submit(_checker_ready)  # started now, not by the next upload
                        checkers.shutdown(wait=False, cancel_futures=True)
                        await run_in_threadpool(sweep_staging, inbox)
                    if len(fatal) > 1024:
                        fatal.clear()
                    fatal[digest] = fatal.get(digest, 0) + 1
                    if fatal[digest] >= 2:
                        raise Refusal(422, _FATAL_TWICE) from None
                    raise Refusal(503, "the upload checker stopped during this upload; send it again",
                                  {"Retry-After": "1"}) from None
            else:
                accepted = await run_in_threadpool(check_upload, bytes(body), inbox, settings.upload)
        except UploadRefused as exc:
            raise Refusal(exc.status, exc.reason) from None
        return {"log_name": accepted.log_name, "n_frames": accepted.n_frames, "n_files": accepted.n_files,
                "notes": list(accepted.notes)}

    return app


class _Measure:
    """Counts and times every answer by its route's template (a pure ASGI wrapper: Starlette's middleware class
    costs a task and a stream per request)."""

    def __init__(self, app, requests: Counter, latency: Histogram) -> None:
        self.app, self.requests, self.latency = app, requests, latency

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start, status = time.perf_counter(), [500]

        async def sending(message):
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, sending)
        finally:
            endpoint = getattr(scope.get("route"), "path", "unmatched")
            self.requests.labels(endpoint, str(status[0])).inc()
            self.latency.labels(endpoint).observe(time.perf_counter() - start)
