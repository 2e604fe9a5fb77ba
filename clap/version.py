"""Code versions for cache keys.

Prefect's TASK_SOURCE policy hashes only a task's own lines, so a change in the
library code a task calls would not invalidate its cache. The code version of a
stage is a hash of the source files of the library packages it depends on,
computed once per process on first use (never at import time).
"""

from __future__ import annotations

import functools
import hashlib
import importlib
from pathlib import Path

from clap import __version__


@functools.cache
def code_version(*modules: str) -> str:
    """``<package version>+<hash of the named modules' sources>``.

    ``modules`` are dotted names of packages or modules (``"clap.navsim"``);
    a package contributes every ``.py`` and ``.yaml`` file below it.
    """
    h = hashlib.blake2b(digest_size=8)
    for name in sorted(modules):
        module = importlib.import_module(name)
        origin = Path(module.__file__)
        if origin.name == "__init__.py":  # a package: its code and its declarations (catalog.yaml)
            files = sorted([*origin.parent.rglob("*.py"), *origin.parent.rglob("*.yaml")])
        else:
            files = [origin]
        for path in files:
            h.update(str(path.relative_to(origin.parent.parent)).encode())
            h.update(path.read_bytes())
    return f"{__version__}+{h.hexdigest()}"
