"""Find a split's log pickles and fingerprint them for cache keys.

A log's fingerprint covers the pickle's bytes and, per camera folder, its
listing and modification time: downloading a missing image changes what
ingestion produces (a frame leaves quarantine) without touching the pickle, and
re-rendered or re-downloaded images (written by rename, as downloaders and the
world writer do) change the folder's time. An image overwritten in place with
the same name is not seen; content hashes of every image would cost more than
the whole ingestion.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from clap.errors import ClapError
from clap.hashing import combine, file_digest
from clap.navsim import CAMERAS
from clap.navsim.reader import QuarantineEntry


@dataclass(frozen=True, slots=True)
class LogRef:
    """A reference to one log file, small enough to be a task parameter."""

    navsim_root: str  # absolute
    split: str
    log_name: str
    fingerprint: str

    @property
    def path(self) -> Path:
        return Path(self.navsim_root) / "navsim_logs" / self.split / f"{self.log_name}.pkl"

    @property
    def source(self) -> str:
        return f"navsim_logs/{self.split}/{self.log_name}.pkl"


def log_paths(navsim_root: Path, split: str) -> list[Path]:
    folder = navsim_root / "navsim_logs" / split
    if not folder.is_dir():
        raise ClapError(f"{folder} does not exist; expected <navsim-root>/navsim_logs/<split>/*.pkl")
    paths = sorted(folder.glob("*.pkl"))
    if not paths:
        raise ClapError(f"{folder} holds no .pkl log files")
    for p in paths:
        try:
            p.name.encode("utf-8")
        except UnicodeEncodeError:  # bytes that are not UTF-8, which Python keeps as lone surrogates
            raise ClapError(f"{folder}: the file name {ascii(p.name)} is not UTF-8; rename it (the catalog stores "
                            "log names as text)") from None
    return paths


def fingerprint_log(navsim_root: Path, split: str, log_name: str) -> str:
    pickle_path = navsim_root / "navsim_logs" / split / f"{log_name}.pkl"
    parts = [file_digest(pickle_path)]
    sensor_dir = navsim_root / "sensor_blobs" / split / log_name
    for cam in CAMERAS:
        try:
            folder_time = os.stat(sensor_dir / cam).st_mtime_ns
            with os.scandir(sensor_dir / cam) as entries:
                names = sorted(e.name for e in entries)
        except FileNotFoundError:
            folder_time, names = 0, []
        parts.append(f"{cam}:{len(names)}:{folder_time}:" + combine(names))
    return combine(parts)


def discover_logs(navsim_root: str | Path, split: str) -> list[LogRef]:
    root = Path(navsim_root).expanduser().resolve()
    return [
        LogRef(str(root), split, p.stem, fingerprint_log(root, split, p.stem))
        for p in log_paths(root, split)
    ]


@dataclass(frozen=True, slots=True)
class SplitLogs:
    """A split's logs from the sources and an inbox of uploads, ingested together in one commit."""

    logs: tuple[LogRef, ...]
    # inbox logs whose name a source log already has: not ingested (a log name is one log in the catalog), but
    # recorded in the quarantine table, so an upload that lost to a source log is seen, not silently dropped
    shadowed: tuple[QuarantineEntry, ...] = ()


def discover_split(navsim_root: str | Path, split: str, inbox: str | Path | None = None) -> SplitLogs:
    """The split's logs under ``navsim_root``, then the inbox's: an inbox without the split, or with no log in it
    yet, adds nothing (uploads arrive one by one); the sources must hold the split."""
    logs = discover_logs(navsim_root, split)
    if inbox is None:
        return SplitLogs(tuple(logs))
    root = Path(inbox).expanduser().resolve()
    if not (root / "navsim_logs" / split).is_dir() or not any((root / "navsim_logs" / split).glob("*.pkl")):
        return SplitLogs(tuple(logs))
    taken = {log.log_name: log for log in logs}
    shadowed = []
    for log in discover_logs(root, split):
        first = taken.get(log.log_name)
        if first is None:
            logs.append(log)
            continue
        shadowed.append(QuarantineEntry(
            source=log.source, action="dropped_file", log_name=log.log_name,
            reason=f"{log.path}: an upload named like the source log {first.path}, which is the one ingested (a log "
                   "name is one log in the catalog); upload it again under a name of its own"))
    return SplitLogs(tuple(logs), tuple(shadowed))
