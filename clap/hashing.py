"""Stable hashes for cache keys and lineage.

Cache keys must be identical across processes and machines, so nothing here
hashes Python object identities or pickles: settings are hashed through a
canonical JSON form and files through their bytes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any


def _canonical(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _canonical(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, (set, frozenset)):
        return sorted(_canonical(v) for v in value)
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and value != value:
        return "NaN"
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    raise TypeError(f"cannot hash a {type(value).__name__} stably; pass plain data or a frozen dataclass")


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no whitespace: the same bytes for equal data."""
    return json.dumps(_canonical(value), sort_keys=True, separators=(",", ":"), allow_nan=False)


def stable_hash(*parts: Any, length: int = 16) -> str:
    """Hex digest (``length`` characters) of the canonical JSON of ``parts``."""
    digest = hashlib.blake2b(canonical_json(list(parts)).encode(), digest_size=32)
    return digest.hexdigest()[:length]


def file_digest(path: str | Path) -> str:
    """Full blake2b hex digest of a file's bytes, read in chunks."""
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, lambda: hashlib.blake2b(digest_size=32)).hexdigest()


def bytes_digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def combine(digests: Iterable[str]) -> str:
    """Order-sensitive digest of several digests."""
    h = hashlib.blake2b(digest_size=32)
    for d in digests:
        h.update(d.encode())
        h.update(b"\0")
    return h.hexdigest()


def canonical_safetensors(data: bytes) -> bytes:
    """The same safetensors file with its header's keys in sorted order.

    The library writes the ``__metadata__`` mapping in the order of a Rust hash map, which changes from process to
    process, so the same weights and metadata gave files with other bytes, and other content addresses, in every
    run. The tensors' offsets are relative to the data after the header, so only the header is rewritten."""
    import json
    import struct

    (size,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + size])
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)  # the library pads its header to 8 bytes too
    return struct.pack("<Q", len(text)) + text + data[8 + size:]
