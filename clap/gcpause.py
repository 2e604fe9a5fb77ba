"""Pause Python's cyclic garbage collector around allocation-heavy, cycle-free work.

Unpickling a NAVSIM log creates hundreds of thousands of dicts and arrays and
no reference cycles; the collector's generation-0 passes over them cost about
half of ``pickle.load`` (docs/benchmarks.md). Reference counting still frees
everything; only the cycle search is deferred. The pause is counted, so
overlapping pauses from several threads end when the last one ends.
"""

from __future__ import annotations

import contextlib
import gc
import threading
from collections.abc import Iterator

_lock = threading.Lock()
_depth = 0
_was_enabled = False


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    global _depth, _was_enabled
    with _lock:
        if _depth == 0:
            _was_enabled = gc.isenabled()
            gc.disable()
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0 and _was_enabled:
                gc.enable()
