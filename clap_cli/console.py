"""How every command talks to its user: one console for results and one for errors, one line per failure, and
Prefect quiet unless asked (``--debug``)."""

from __future__ import annotations

import functools
import os
import sys

import typer
from rich.console import Console

from clap.errors import ClapError


class _LazyConsole:
    """A rich console made at first use, so it sees the streams of the moment.

    Off a terminal (logs of scheduled runs, pipes) tables get a wide fixed
    width instead of rich's 80 columns, so they do not fold into unreadable cells.
    """

    def __init__(self, stderr: bool = False) -> None:
        self._stderr = stderr

    def print(self, *args, **kwargs) -> None:
        stream = sys.stderr if self._stderr else sys.stdout
        width = None if stream.isatty() else 200
        Console(stderr=self._stderr, soft_wrap=True, width=width).print(*args, **kwargs)


out = _LazyConsole()
err = _LazyConsole(stderr=True)
state = {"debug": False}


def cli_errors(fn):
    """One clear line and a non-zero exit for any failure; the traceback only with --debug."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort):
            raise
        except ClapError as exc:
            if state["debug"]:
                raise
            err.print(f"[red]error:[/red] {exc}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except Exception as exc:  # a bug or an infrastructure failure: still one line
            if state["debug"]:
                raise
            err.print(f"[red]error:[/red] {type(exc).__name__}: {exc} (rerun with --debug for the traceback)",
                      highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None

    return wrapper


def quiet_prefect() -> None:
    """Prefect settings for an interactive run; set before Prefect is imported."""
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    # A first run against a new PREFECT_HOME migrates a fresh SQLite database before the ephemeral API answers: a
    # one-task flow took 31-34 s there on a 2-core VM (2026-12-17) and timed out at Prefect's 20 s default, so
    # `clap demo` failed on a fresh machine.
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")
    if not state["debug"]:
        os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
        os.environ.setdefault("PREFECT_LOGGING_LOGGERS_PREFECT_LEVEL", "WARNING")
    from orchestration.server import use_server

    server = use_server()
    if server is not None and not server.reused:
        err.print(f"started a Prefect server for this and later commands: {server.ui} (pid {server.pid}; "
                  "`clap server stop` ends it)", highlight=False, soft_wrap=True)
