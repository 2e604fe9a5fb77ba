"""``clap server``: the Prefect server the commands share (orchestration/server.py)."""

from __future__ import annotations

import typer
from clap_cli.console import cli_errors, out

app = typer.Typer()

server_app = typer.Typer(help="The Prefect server every clap command shares (started by the first one).",
                         no_args_is_help=True)
app.add_typer(server_app, name="server")


@server_app.command("status")
@cli_errors
def status() -> None:
    """Whether a server is running under this PREFECT_HOME, and where."""
    from orchestration.server import AUTH_FILE, find_server, prefect_home, server_mode

    import os

    info = find_server()
    if info is None:
        if os.environ.get("PREFECT_API_URL"):
            then = f"commands use PREFECT_API_URL={os.environ['PREFECT_API_URL']}"
        elif server_mode() == "ephemeral":
            then = "CLAP_PREFECT_SERVER=ephemeral: each command runs Prefect's own API inside it"
        else:
            then = "the next command that runs a flow starts one"
        out.print(f"no clap Prefect server under {prefect_home()}; {then}")
        return
    out.print(f"running: {info.ui} (API {info.url}), pid {info.pid}, since {info.started}; log {info.log}; "
              f"the UI asks for the auth string in {prefect_home() / AUTH_FILE}")


@server_app.command("start")
@cli_errors
def start() -> None:
    """Start the shared server now (or find the running one). It refuses API requests without the auth string it
    keeps in $PREFECT_HOME/clap-server.auth (0600), which every clap command sends."""
    from orchestration.server import AUTH_FILE, ensure_server, prefect_home

    info = ensure_server()
    out.print(f"{'already running' if info.reused else 'started'}: {info.ui}, pid {info.pid}; log {info.log}; "
              f"auth string in {prefect_home() / AUTH_FILE} (the UI asks for it)")


@server_app.command("stop")
@cli_errors
def stop() -> None:
    """Stop the shared server; later commands start a new one."""
    from orchestration.server import prefect_home, stop_server

    info = stop_server()
    out.print(f"stopped the server at {info.ui} (pid {info.pid})" if info is not None
              else f"no clap Prefect server was running under {prefect_home()}")
