"""The vehicle's side of the service: find the roadblock at the vehicle's pose, fetch that roadblock's pair for the
backbone the vehicle runs, keep it keyed by roadblock and ETag, and say when the bare planner must drive instead.

A fetch sends the cached ETag; a 304 keeps the cached bytes, a 200 replaces them once their SHA-256 equals the ETag
(the pair files are content-addressed: bytes damaged on the way are refused). The bare planner drives when the
service cannot be reached, when it refuses (a revoked token, a rate limit), when the roadblock runs the frozen
planner (404) and when its pairs are another backbone's (409). A cached pair is applied only after the service
confirmed it: a pair rolled back while the vehicle was offline is never applied from the cache.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import httpx

from clap.errors import ClapError

log = logging.getLogger("clap.v2x.client")


@dataclass(frozen=True, slots=True)
class FetchedPair:
    roadblock_id: str
    etag: str
    method: str
    layer: int
    version: int
    data: bytes  # the safetensors bytes (clap.prompting.prompt_set.prompts_from_bytes reads them)
    revalidated: bool  # a 304: the cached bytes are still current


@dataclass(frozen=True, slots=True)
class Outcome:
    """What one fetch decided: the pair to apply, or None and why the bare planner drives."""

    pair: FetchedPair | None
    reason: str  # "" with a pair; else frozen | other-backbone | unreachable | refused-<status>


class V2XClient:
    def __init__(self, base_url: str, token: str, backbone_hash: str, cache_dir: str | Path | None = None,
                 timeout_s: float = 2.0, verify=True, transport: httpx.BaseTransport | None = None) -> None:
        self.backbone_hash = backbone_hash
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self._memory: dict[str, FetchedPair] = {}
        self.http = httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {token}"},
                                 timeout=timeout_s, verify=verify, transport=transport)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> "V2XClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------------ the cache
    def _cache_files(self, roadblock_id: str) -> tuple[Path, Path] | None:
        if self.cache_dir is None:
            return None
        key = hashlib.sha256(f"{roadblock_id}\0{self.backbone_hash}".encode()).hexdigest()[:32]
        return self.cache_dir / f"{key}.json", self.cache_dir / f"{key}.safetensors"

    def cached(self, roadblock_id: str) -> FetchedPair | None:
        if roadblock_id in self._memory:
            return self._memory[roadblock_id]
        files = self._cache_files(roadblock_id)
        if files is None or not files[0].is_file() or not files[1].is_file():
            return None
        try:
            meta, data = json.loads(files[0].read_text()), files[1].read_bytes()
            if meta.get("roadblock_id") != roadblock_id or f'"{hashlib.sha256(data).hexdigest()}"' != meta.get("etag"):
                return None  # another roadblock's, or bytes that changed on disk: fetched again
            pair = FetchedPair(roadblock_id, meta["etag"], str(meta["method"]), int(meta["layer"]),
                               int(meta["version"]), data, False)
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return None  # a record cut short (power lost mid-write) or not one of ours: fetched again
        self._memory[roadblock_id] = pair
        return pair

    def _keep(self, pair: FetchedPair) -> None:
        self._memory[pair.roadblock_id] = pair
        files = self._cache_files(pair.roadblock_id)
        if files is None:
            return
        files[0].parent.mkdir(parents=True, exist_ok=True)
        for path, content in ((files[1], pair.data), (files[0], json.dumps(
                {"roadblock_id": pair.roadblock_id, "etag": pair.etag, "method": pair.method, "layer": pair.layer,
                 "version": pair.version}).encode())):
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            tmp.write_bytes(content)
            os.replace(tmp, path)

    def _forget(self, roadblock_id: str) -> None:
        self._memory.pop(roadblock_id, None)
        for path in self._cache_files(roadblock_id) or ():
            path.unlink(missing_ok=True)

    # ------------------------------------------------------------------------------------------------ requests
    def lookup(self, x: float, y: float, heading: float) -> str | None:
        """The roadblock at a global pose, or None (off the map, or the service unreachable)."""
        try:
            response = self.http.get("/v1/lookup", params={"x": repr(float(x)), "y": repr(float(y)),
                                                           "heading": repr(float(heading))})
        except httpx.TransportError as exc:
            log.warning("lookup: the service is unreachable (%s)", type(exc).__name__)
            return None
        if response.status_code == 404:
            return None
        if response.status_code != 200:
            log.warning("lookup refused: %d %s", response.status_code, _detail(response))
            return None
        return response.json()["roadblock_id"]

    def fetch(self, roadblock_id: str) -> Outcome:
        """The pair to apply on ``roadblock_id`` now, or why the bare planner drives."""
        cached = self.cached(roadblock_id)
        headers = {"If-None-Match": cached.etag} if cached else {}
        try:
            response = self.http.get(f"/v1/roadblocks/{roadblock_id}/prompt", params={"backbone": self.backbone_hash},
                                     headers=headers)
        except httpx.TransportError as exc:
            log.warning("fetch %s: the service is unreachable (%s); the bare planner drives", roadblock_id,
                        type(exc).__name__)
            return Outcome(None, "unreachable")
        status = response.status_code
        if status == 304 and cached is not None:
            pair = dataclasses.replace(cached, version=int(response.headers.get("x-clap-version", cached.version)),
                                       revalidated=True)
            self._keep(pair)
            return Outcome(pair, "")
        if status == 200:
            etag = response.headers.get("etag", "")
            if f'"{hashlib.sha256(response.content).hexdigest()}"' != etag:
                log.warning("fetch %s: the bytes do not match their ETag; the bare planner drives", roadblock_id)
                return Outcome(None, "damaged")
            pair = FetchedPair(roadblock_id, etag, response.headers["x-clap-method"],
                               int(response.headers["x-clap-layer"]), int(response.headers["x-clap-version"]),
                               response.content, False)
            self._keep(pair)
            return Outcome(pair, "")
        if status in (404, 409):
            self._forget(roadblock_id)
            return Outcome(None, "frozen" if status == 404 else "other-backbone")
        log.warning("fetch %s refused: %d %s; the bare planner drives", roadblock_id, status, _detail(response))
        return Outcome(None, f"refused-{status}")

    def upload(self, archive: bytes) -> dict:
        """Send one packed log (clap.v2x.pack.pack_log); the service's answer, or ClapError with its reason."""
        response = self.http.post("/v1/traces", content=archive, headers={"Content-Type": "application/x-tar"},
                                  timeout=max(30.0, self.http.timeout.read or 0))
        if response.status_code != 201:
            raise ClapError(f"upload refused: {response.status_code} {_detail(response)}")
        return response.json()


def _detail(response: httpx.Response) -> str:
    try:
        return str(response.json().get("detail", ""))
    except ValueError:
        return response.text[:200]
