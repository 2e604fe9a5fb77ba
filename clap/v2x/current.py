"""What the service hands a vehicle: each roadblock's current prompt pair per backbone, read from the catalog's
``prompt_registry`` and reread whenever that table gets a new version, so a promotion or a rollback is what the
next request sees, without a restart.

Checking the version costs a Delta log listing; on a local catalog the log folder's modification time tells first
whether there can be a new version (one ``stat`` a request), on an object store the version is asked for at most
every ``poll_s``. Pair files are content-addressed and never change, so their bytes are kept once read.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

from clap.catalog import Catalog, FileRef
from clap.promote.registry import TABLE, read_rows, stacks


@dataclass(frozen=True, slots=True)
class ServedPair:
    roadblock_id: str
    backbone_hash: str
    method: str
    seed: int | None
    layer: int
    path: str  # relative to the catalog root; its stem is the bytes' SHA-256
    version: int  # the registry's sequence number of the decision that made it current
    promoted_at: str
    train_seconds: float | None

    @property
    def etag(self) -> str:
        return f'"{self.digest}"'

    @property
    def digest(self) -> str:
        return self.path.rsplit("/", 1)[-1].split(".")[0]


@dataclass(frozen=True, slots=True)
class Snapshot:
    table_version: int | None
    pairs: dict[str, dict[str, ServedPair]]  # roadblock -> backbone -> its current (non-frozen) pair


def _snapshot(catalog: Catalog, version: int | None) -> Snapshot:
    """The current pairs as of the registry's ``version`` (the one just read)."""
    if version is None:
        return Snapshot(None, {})
    rows = read_rows(catalog)
    seconds = {}
    if catalog.version("prompts") is not None:
        prompts = catalog.read_table("prompts", columns=["path", "train_seconds"]).to_pandas()
        seconds = dict(zip(prompts.path, prompts.train_seconds))
    changes = rows[rows.outcome.isin(["promoted", "rolled_back"])]
    last = {(rb, bb): (int(seq), str(at)) for rb, bb, seq, at in
            zip(changes.roadblock_id, changes.backbone_hash, changes.sequence, changes.decided_at)}
    pairs: dict[str, dict[str, ServedPair]] = {}
    for (rb, bb), stack in stacks(rows).items():
        if not stack or stack[-1].frozen:
            continue
        pair = stack[-1]
        sequence, since = last[(rb, bb)]
        pairs.setdefault(rb, {})[bb] = ServedPair(rb, bb, pair.method, pair.seed, pair.layer or 0, pair.path,
                                                  sequence, since, seconds.get(pair.path))
    return Snapshot(version, pairs)


class CurrentPrompts:
    """The registry as the service reads it; thread-safe (uvicorn may run handlers in a thread pool)."""

    def __init__(self, catalog: Catalog, poll_s: float = 1.0, cache_files: int = 4096) -> None:
        self.catalog = catalog
        self.poll_s = poll_s
        local = "://" not in catalog.root or catalog.root.startswith("file://")
        self._log_dir = Path(catalog.table_uri(TABLE).removeprefix("file://")) / "_delta_log" if local else None
        self._lock = threading.Lock()
        self._stamp: float | None = None
        self._checked = 0.0
        self._snapshot = Snapshot(None, {})
        self._files: OrderedDict[str, bytes] = OrderedDict()
        self._cache_files = cache_files
        self.refresh(force=True)

    def _changed_stamp(self) -> bool:
        if self._log_dir is not None:
            try:
                stamp = self._log_dir.stat().st_mtime_ns
            except FileNotFoundError:
                stamp = None
            if stamp == self._stamp:
                return False
            self._stamp = stamp
            return True
        now = time.monotonic()
        if now - self._checked < self.poll_s:
            return False
        self._checked = now
        return True

    def refresh(self, force: bool = False) -> Snapshot:
        with self._lock:
            if self._changed_stamp() or force:
                version = self.catalog.version(TABLE)
                if version != self._snapshot.table_version:
                    self._snapshot = _snapshot(self.catalog, version)
            return self._snapshot

    def pair(self, roadblock_id: str, backbone_hash: str | None) -> tuple[ServedPair | None, dict[str, ServedPair]]:
        """(the pair for that backbone or None, every backbone's current pair of the roadblock)."""
        mine = self.refresh().pairs.get(roadblock_id, {})
        return (mine.get(backbone_hash) if backbone_hash else None), mine

    def file(self, pair: ServedPair) -> bytes:
        with self._lock:
            data = self._files.get(pair.path)
            if data is not None:
                self._files.move_to_end(pair.path)
                return data
        data = self.catalog.read_file(FileRef("prompt_weights", pair.path, pair.digest, 0))
        with self._lock:
            self._files[pair.path] = data
            while len(self._files) > self._cache_files:
                self._files.popitem(last=False)
        return data
