"""The V2X service under load (issue 30): a registry of N roadblocks, the service started as `clap v2x serve`, and
simulated vehicles on loopback.

Setup: a geofence of N square roadblocks on a grid, a prompt pair promoted on every one (20 distinct pair files,
shared), a fleet token for every 10 vehicles, and tiny valid NAVSIM logs to upload. Each vehicle holds one keep-
alive connection and drives its own five roadblocks, repeating: a lookup at a random pose in one, the prompt fetch
of that roadblock (a full 200 the first time it sees it, a 304 revalidation after), and, once in ``--upload-every``
rounds of the whole fleet, an upload of a log of its own. All vehicles run at once (``--vehicles`` connections),
together offering ``--rate`` requests a second (0: as fast as the service answers), until ``--requests`` are
answered or ``--seconds`` pass. The client is a bare asyncio HTTP/1.1 speaker, so the client's own cost stays small
next to the server's on the same cores.

Reported per endpoint: requests, errors (5xx, refused connections, timeouts; a 4xx is also an error here, since
every request is valid), requests a second over the whole run, p50 and p99 latency.

Usage: python -m benchmarks.v2x [--roadblocks 10000] [--vehicles 1000] [--requests 60000] [--seconds 120]
       [--workers 2] [--upload-every 200] [--rate 3300] [--quick]
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import platform
import random
import shutil
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

# issue 30's goals: 3,000 lookups or 304 revalidations a second (read as the two together: what a fleet's vehicles
# send as they enter roadblocks they know), each with p99 <= 25 ms, and a full pair fetch with p99 <= 50 ms
CHEAP = ("lookup", "revalidate")
CHEAP_RPS = 3000
P99_S = {"lookup": 0.025, "revalidate": 0.025, "fetch": 0.050}


def build_registry(root: Path, n_roadblocks: int) -> tuple[Path, Path, str]:
    """(catalog, geofence, backbone hash): N square roadblocks of 40 m on a grid, each with a current pair."""
    import torch

    from clap.catalog import Catalog
    from clap.promote.registry import Decision, Pair, record
    from clap.prompting.prompt_set import PromptSet, store_prompts

    side = int(np.ceil(np.sqrt(n_roadblocks)))
    features = []
    for k in range(n_roadblocks):
        x0, y0 = (k % side) * 40.0, (k // side) * 40.0
        ring = [[x0, y0], [x0 + 40, y0], [x0 + 40, y0 + 40], [x0, y0 + 40], [x0, y0]]
        features.append({"type": "Feature", "properties": {"roadblock_id": f"rb-{k:05d}"},
                         "geometry": {"type": "Polygon", "coordinates": [ring]}})
    geofence = root / "roadblocks.geojson"
    geofence.write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    catalog = Catalog(root / "catalog")
    backbone = "0123456789abcdef"
    generator = torch.Generator().manual_seed(0)
    pairs = [Pair(store_prompts(catalog, PromptSet("clap", (torch.randn(1, 4, 64, generator=generator),
                                                            torch.randn(1, 4, 64, generator=generator)), None)).path,
                  "clap", 0, 2, "test") for _ in range(20)]
    decisions = [Decision(f"rb-{k:05d}", backbone, "promote", "promoted", pairs[k % len(pairs)], Pair(), "benchmark")
                 for k in range(n_roadblocks)]
    record(catalog, decisions, datetime.now(timezone.utc).isoformat(timespec="seconds"), "benchmark", None)
    return root / "catalog", geofence, backbone


def upload_archives(root: Path, n: int) -> list[bytes]:
    """``n`` packed logs of 6 frames each, every one a log name of its own."""
    from clap.navsim.sample import arc_poses, drive
    from clap.navsim.writer import tiny_jpeg, write_camera_files, write_log
    from clap.v2x.pack import pack_log

    folder = root / "uploads-src"
    jpeg = tiny_jpeg(seed=1)
    out = []
    for k in range(n):
        name = f"2030.01.01.00.00.00_veh-bench_{k:05d}"
        frames = drive(name, arc_poses(6, (10.0, 10.0, 0.0), 5.0, 0.0), 5.0)
        write_log(folder, "trainval", name, frames)
        for frame in frames:
            write_camera_files(folder, "trainval", frame, jpeg)
        out.append(pack_log(folder, "trainval", name))
    return out


class Connection:
    """One keep-alive HTTP/1.1 connection: request, then read the status, headers and a Content-Length body."""

    def __init__(self, reader, writer, host: str) -> None:
        self.reader, self.writer, self.host = reader, writer, host

    async def request(self, method: str, target: str, headers: dict[str, str], body: bytes = b"") -> tuple[int, dict]:
        head = [f"{method} {target} HTTP/1.1", f"Host: {self.host}"] + [f"{k}: {v}" for k, v in headers.items()]
        if body or method == "POST":
            head.append(f"Content-Length: {len(body)}")
        self.writer.write(("\r\n".join(head) + "\r\n\r\n").encode() + body)
        status_line = await self.reader.readline()
        if not status_line:
            raise ConnectionError("closed")
        status = int(status_line.split()[1])
        answer = {}
        while True:
            line = await self.reader.readline()
            if line in (b"\r\n", b""):
                break
            key, _, value = line.decode().partition(":")
            answer[key.strip().lower()] = value.strip()
        length = int(answer.get("content-length", 0))
        if length:
            await self.reader.readexactly(length)
        return status, answer


async def vehicle(k: int, port: int, token: str, route: list[int], side: int, uploads: list[bytes],
                  upload_every: int, deadline: float, budget: list[int], samples: dict[str, list[float]],
                  errors: dict[str, int], interval: float = 0.0, rounds: list[int] | None = None) -> None:
    """One vehicle's rounds; ``interval`` > 0: a round starts every ``interval`` seconds (an open loop: latency is
    then measured at the offered rate, not at whatever rate 1,000 requests always in flight make)."""
    rng = random.Random(k)
    next_round = time.monotonic() + rng.uniform(0, interval)
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
    except OSError:
        errors["connect"] = errors.get("connect", 0) + 1
        return
    conn = Connection(reader, writer, f"127.0.0.1:{port}")
    auth = {"Authorization": f"Bearer {token}"}
    seen: dict[int, str] = {}
    rounds = [0] if rounds is None else rounds  # every vehicle's rounds: one upload in upload_every of the fleet's

    async def timed(name: str, method: str, target: str, headers: dict, body: bytes = b"", ok=(200,)):
        start = time.perf_counter()
        try:
            status, answer = await asyncio.wait_for(conn.request(method, target, headers, body), 30)
        except (OSError, ConnectionError, asyncio.TimeoutError, asyncio.IncompleteReadError, ValueError):
            errors[name] = errors.get(name, 0) + 1
            return None, {}
        samples.setdefault(name, []).append(time.perf_counter() - start)
        if status not in ok:
            errors[name] = errors.get(name, 0) + 1
        return status, answer

    try:
        while budget[0] > 0 and time.monotonic() < deadline:
            if interval > 0:
                await asyncio.sleep(max(0.0, next_round - time.monotonic()))
                next_round += interval
            budget[0] -= 2
            rounds[0] += 1
            fleet_round = rounds[0]  # read now: other vehicles move the counter while this one waits
            rb = rng.choice(route)  # a vehicle drives its own few roadblocks: revisits revalidate
            x, y = (rb % side) * 40.0 + rng.uniform(1, 39), (rb // side) * 40.0 + rng.uniform(1, 39)
            await timed("lookup", "GET", f"/v1/lookup?x={x:.2f}&y={y:.2f}&heading=0.1", auth)
            target = f"/v1/roadblocks/rb-{rb:05d}/prompt?backbone=0123456789abcdef"
            if rb in seen:
                await timed("revalidate", "GET", target, {**auth, "If-None-Match": seen[rb]}, ok=(304,))
            else:
                status, answer = await timed("fetch", "GET", target, auth)
                if status == 200:
                    seen[rb] = answer["etag"]
            if uploads and fleet_round % upload_every == 0:
                budget[0] -= 1
                await timed("upload", "POST", "/v1/traces", {**auth, "Content-Type": "application/x-tar"},
                            uploads.pop(), ok=(201,))
    finally:
        writer.close()


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.array(values), q)) if values else float("nan")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser()
    parser.add_argument("--roadblocks", type=int, default=10_000)
    parser.add_argument("--vehicles", type=int, default=1000)
    parser.add_argument("--requests", type=int, default=60_000)
    parser.add_argument("--seconds", type=float, default=120.0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--upload-every", type=int, default=200)
    # the goals are judged at an offered rate: with every vehicle sending its next request the moment the last is
    # answered, 1,000 requests are always in flight and each waits for the 999 before it (latency = 1,000 / rate)
    parser.add_argument("--rate", type=float, default=3300.0, help="offered requests/s over all vehicles (0: each "
                        "vehicle sends its next request as soon as the last is answered: the service's capacity)")
    parser.add_argument("--quick", action="store_true", help="200 roadblocks, 20 vehicles, 600 requests")
    parser.add_argument("--scratch", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.quick:
        args.roadblocks, args.vehicles, args.requests, args.workers, args.upload_every = 200, 20, 600, 1, 10
        args.rate = 0.0

    import socket

    from clap.v2x.tokens import TokenStore

    scratch = args.scratch or Path(tempfile.mkdtemp(prefix="clap-bench-v2x-"))
    scratch.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    catalog, geofence, _ = build_registry(scratch, args.roadblocks)
    store = TokenStore(scratch / "tokens.json")
    tokens = [store.create(f"fleet-{i}", ["prompts:read", "traces:write"])[1]
              for i in range(max(1, args.vehicles // 10))]
    archives = upload_archives(scratch, args.requests // (2 * args.upload_every) + 1)
    setup_s = time.perf_counter() - t0
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    log = open(scratch / "serve.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "clap_cli.main", "v2x", "serve", "--catalog", str(catalog),
                             "--roadblocks", str(geofence), "--tokens", str(scratch / "tokens.json"),
                             "--inbox", str(scratch / "inbox"), "--port", str(port), "--workers", str(args.workers),
                             "--rate", "1e9", "--burst", "1000000000"], stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1) as probe:
                    probe.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
                    if probe.recv(64).startswith(b"HTTP/1.1 200"):
                        break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"the service did not start: {(scratch / 'serve.log').read_text()[-2000:]}")
            time.sleep(0.3)
        time.sleep(1.0 if args.workers > 1 else 0.0)  # every worker up
        side = int(np.ceil(np.sqrt(args.roadblocks)))
        samples: dict[str, list[float]] = {}
        errors: dict[str, int] = {}
        budget = [args.requests]

        async def run() -> float:
            start = time.perf_counter()
            stop = time.monotonic() + args.seconds
            routes = [random.Random(10_000 + k).sample(range(args.roadblocks), min(5, args.roadblocks))
                      for k in range(args.vehicles)]
            interval = 2 * args.vehicles / args.rate if args.rate > 0 else 0.0  # two requests a round
            rounds = [0]
            await asyncio.gather(*(vehicle(k, port, tokens[k % len(tokens)], routes[k], side, archives,
                                           args.upload_every, stop, budget, samples, errors, interval, rounds)
                                   for k in range(args.vehicles)))
            return time.perf_counter() - start

        # the client's own garbage collections would stall every vehicle at once and be counted as the service's
        # latency: the setup's objects are frozen out of them
        gc.collect()
        gc.freeze()
        wall = asyncio.run(run())
    finally:
        proc.terminate()
        proc.wait(30)
        log.close()
    endpoints = {}
    for name in ("lookup", "fetch", "revalidate", "upload"):
        values = samples.get(name, [])
        endpoints[name] = {"requests": len(values), "errors": errors.get(name, 0), "rps": len(values) / wall,
                           "p50_ms": 1000 * percentile(values, 50), "p99_ms": 1000 * percentile(values, 99)}
    total = sum(e["requests"] for e in endpoints.values())
    doc = {"date": f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC", "machine": platform.node(),
           "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "roadblocks": args.roadblocks,
           "vehicles": args.vehicles, "workers": args.workers, "offered_rps": args.rate or None,
           "setup_s": setup_s, "wall_s": wall,
           "requests": total, "rps": total / wall, "connect_errors": errors.get("connect", 0),
           "endpoints": endpoints}
    cheap = sum(endpoints[name]["rps"] for name in CHEAP)
    goals = [f"lookups + revalidations >= {CHEAP_RPS} rps: {'met' if cheap >= CHEAP_RPS else 'NOT met'} "
             f"({cheap:.0f})"]
    for name, limit in P99_S.items():
        e = endpoints[name]
        goals.append(f"{name} p99 <= {1000 * limit:.0f} ms: {'met' if e['p99_ms'] <= 1000 * limit else 'NOT met'} "
                     f"({e['p99_ms']:.1f} ms)")
    n_errors = sum(e["errors"] for e in endpoints.values()) + doc["connect_errors"]
    goals.append(f"no error at {args.vehicles} vehicles: {'met' if n_errors == 0 else f'NOT met ({n_errors})'}")
    doc["goals"] = goals
    print("| endpoint | requests | errors | requests/s | p50 ms | p99 ms |\n|---|---|---|---|---|---|")
    for name, e in endpoints.items():
        print(f"| {name} | {e['requests']:,} | {e['errors']} | {e['rps']:,.0f} | {e['p50_ms']:.1f} | "
              f"{e['p99_ms']:.1f} |")
    print(f"{total:,} requests from {args.vehicles} vehicles in {wall:.1f} s ({total / wall:,.0f}/s), "
          f"{args.workers} worker(s), {args.roadblocks:,} roadblocks")
    for line in goals:
        print("goal:", line)
    (scratch / "v2x.json").write_text(json.dumps(doc, indent=1))
    if args.scratch is None:
        shutil.rmtree(scratch, ignore_errors=True)
    return doc


if __name__ == "__main__":
    main()
