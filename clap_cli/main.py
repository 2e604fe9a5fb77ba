"""The ``clap`` app: every command group put together, and the ``--debug`` switch they share."""

from __future__ import annotations

import typer

from clap_cli import (
    augment,
    catalog,
    demo,
    doctor,
    evaluate,
    ingest,
    labeling,
    navsim,
    planner,
    promote,
    prompts_train,
    refresh,
    runs,
    server,
    v2x,
    world,
)
from clap_cli.console import state

app = typer.Typer(help="CLAP pipeline: NAVSIM ingestion, labeling, prompt training and evaluation.",
                  no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False)


@app.callback()
def _main(debug: bool = typer.Option(False, "--debug", help="Show tracebacks and Prefect's logs.")) -> None:
    state["debug"] = debug


prompts_train.app.add_typer(promote.app)  # promote, rollback, current, history: which pair each roadblock uses
for group, name in ((catalog.app, "catalog"), (navsim.app, "navsim"), (world.app, "world"), (planner.app, "planner"),
                    (prompts_train.app, "prompts")):
    app.add_typer(group, name=name)
for commands in (ingest.app, evaluate.app, demo.app, labeling.app, augment.app, server.app, runs.app, doctor.app,
                 refresh.app, v2x.app):
    app.add_typer(commands)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
