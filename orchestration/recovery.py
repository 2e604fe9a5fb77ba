"""Results from the cache whose staged files are gone, computed again before anything commits them.

A cached task's result is a reference: a staged shard, a prompt file. When a run dies before its commit, those
files are named by no commit, so `clap doctor --repair` may remove them as orphans, while Prefect's cache goes on
handing out the reference. A flow therefore checks the files its results name and submits the tasks whose files
are gone again, past the cache, so a commit never writes a row that names a file that is not there.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from prefect.futures import PrefectFuture, wait


def results_whole(futures: Sequence[PrefectFuture], lost: Callable[[Any], bool],
                  resubmit: Callable[[int], PrefectFuture]) -> list:
    """The results of ``futures`` (all completed); each one ``lost`` says names a missing file is replaced by the
    result of ``resubmit(index)``, a fresh run of that task."""
    results = [f.result() for f in futures]
    again = {i: resubmit(i) for i, result in enumerate(results) if lost(result)}
    if again:
        wait(list(again.values()))
        for i, future in again.items():
            results[i] = future.result()
    return results
