"""Shared task policy: which failures are worth a retry."""

from __future__ import annotations


def retry_on_io_error(task, task_run, state) -> bool:
    """Retry transient I/O failures only; bad data is quarantined, bugs fail fast."""
    exc = getattr(state, "data", None)
    return isinstance(exc, (OSError, TimeoutError))
