"""``clap doctor``: a catalog's integrity, one line per problem; ``--repair`` removes orphans and nothing else."""

from __future__ import annotations

import json

import typer

from clap.catalog import Catalog
from clap.doctor import Report, check, repair

# the exit codes, so a scheduled check can tell damage from garbage
from clap_cli.console import cli_errors, out
from clap_cli.options import CatalogOpt


HEALTHY, DAMAGED, ORPHANS_ONLY = 0, 1, 3


def _exit_code(report: Report) -> int:
    return DAMAGED if report.damage else ORPHANS_ONLY if report.orphans else HEALTHY


app = typer.Typer()


@app.command("doctor")
@cli_errors
def doctor(catalog: str = CatalogOpt,
           repair_orphans: bool = typer.Option(False, "--repair", help="Remove orphans (files no commit "
                                               "references); never a committed row or a file one names."),
           as_json: bool = typer.Option(False, "--json", help="The problems as JSON.")) -> None:
    """Check every table's schema, every file a row references (present, bytes matching its hash), the prompt
    registry's current pairs, and find orphans. Exit 0: healthy; 1: damage; 3: only orphans."""
    from clap.lease import refuse_if_held

    cat = Catalog(catalog)
    report = check(cat)
    removed: list[str] = []
    if repair_orphans and report.orphans:
        refuse_if_held(cat, "clap doctor --repair")  # a running refresh's staged files look like orphans
        removed = repair(cat, report)
        report = check(cat)
    if as_json:
        out.print(json.dumps({"root": report.root, "tables": report.tables, "files_hashed": report.files_hashed,
                              "data_files": report.data_files, "pending": report.pending, "removed": removed,
                              "problems": [{"kind": p.kind, "path": p.path, "reason": p.reason}
                                           for p in report.problems]}, indent=1), highlight=False)
    else:
        for path in removed:
            out.print(f"removed orphan {path}", highlight=False, soft_wrap=True)
        for problem in report.problems:
            out.print(problem.line(), highlight=False, soft_wrap=True)
        out.print(f"catalog {report.root}: {report.tables} tables, {report.data_files} data files and "
                  f"{report.files_hashed} referenced files checked; {len(report.damage)} damaged, "
                  f"{len(report.orphans)} orphans" + (f", {len(removed)} removed" if removed else "")
                  + (f"; {report.pending} journaled answers wait for the next run's commit" if report.pending
                     else ""),
                  highlight=False, soft_wrap=True)
    raise typer.Exit(_exit_code(report))
