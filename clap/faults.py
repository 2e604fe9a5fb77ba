"""Named commit points on every write path, where a fault test may kill the whole run with SIGKILL.

Each durable write (a staged shard or edit, a content-addressed file, a Delta commit) calls ``commit_point(name)``
just before and just after the step that makes it visible. Nothing happens unless ``CLAP_FAULTS`` names a plan,
which only a fault test sets (tests/fault_harness.py): the product never kills itself.

The plan is JSON with a folder shared by every process of the run (worker processes inherit the environment):

- ``{"dir": D, "record": true}``: append each point's name to ``D/points.log`` (how a test enumerates them);
- ``{"dir": D, "kill": NAME, "at": K}``: the K-th time any process of the run reaches NAME, write ``D/killed``
  (the name, the pid) and SIGKILL the process group, so the refresh and its worker processes die together, as
  they do when a machine loses power or the OOM killer takes the job.

Occurrences are counted across processes and threads with one append-only file per name: each arrival appends a
byte through its own descriptor, and the offset it ends at is its number.
"""

from __future__ import annotations

import json
import os
import re
import signal

ENV = "CLAP_FAULTS"
_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def commit_point(name: str) -> None:
    """Mark a commit point; inert unless a fault plan is set in the environment."""
    raw = os.environ.get(ENV)
    if not raw:
        return
    plan = json.loads(raw)
    folder = plan["dir"]
    if plan.get("record"):
        _append(os.path.join(folder, "points.log"), (name + "\n").encode())
        return
    if plan.get("kill") != name:
        return
    count = _append(os.path.join(folder, _SAFE.sub("_", name) + ".count"), b".")
    if count != int(plan.get("at", 1)):
        return
    _append(os.path.join(folder, "killed"), f"{name}\t{os.getpid()}\n".encode(), sync=True)
    try:
        os.killpg(os.getpgrp(), signal.SIGKILL)
    finally:  # not a group leader's group (run by hand): the process itself
        os.kill(os.getpid(), signal.SIGKILL)


def _append(path: str, data: bytes, sync: bool = False) -> int:
    """Append ``data`` atomically; return the file's length after it (this arrival's place in line)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    try:
        os.write(fd, data)
        if sync:
            os.fsync(fd)
        return os.lseek(fd, 0, os.SEEK_CUR)
    finally:
        os.close(fd)
