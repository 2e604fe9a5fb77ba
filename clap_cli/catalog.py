"""``clap catalog list|show|history|export``: read the versioned data catalog."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from clap.catalog import Catalog
from clap_cli.console import cli_errors, out
from clap_cli.options import CatalogOpt

app = typer.Typer(help="Inspect the versioned data catalog.", no_args_is_help=True)


@app.command("list")
@cli_errors
def catalog_list(catalog: str = CatalogOpt) -> None:
    """Every declared dataset with its latest version and row count."""
    cat = Catalog(catalog)
    table = Table(title=f"catalog {cat.root}")
    for col in ("dataset", "kind", "version", "rows", "description"):
        table.add_column(col, overflow="fold")
    for s in cat.summaries():
        table.add_row(s.name, s.kind, "-" if s.version is None else str(s.version),
                      "-" if s.rows is None else f"{s.rows:,}", s.description)
    out.print(table)


@app.command("show")
@cli_errors
def catalog_show(name: str, version: Optional[int] = typer.Option(None, "--version", help="Version to show (default latest)."),
                 catalog: str = CatalogOpt) -> None:
    """Schema, row count and lineage of one version of a dataset."""
    cat = Catalog(catalog)
    spec = cat.spec.get(name)
    out.print(f"[bold]{name}[/bold] ({spec.kind}): {spec.description}")
    out.print(f"producer: {spec.producer}")
    if spec.kind == "table":
        schema = Table(title="schema")
        for col in ("column", "type", "nullable", "doc"):
            schema.add_column(col)
        for c in spec.columns:
            schema.add_row(c.name, c.type, "yes" if c.nullable else "no", c.doc)
        out.print(schema)
        if cat.version(name) is None:
            out.print("not written yet")
            return
        shown = cat.version(name) if version is None else version
        out.print(f"version {shown}: {cat.scan(name, shown).count_rows():,} rows; partitioned by {list(spec.partition_by)}")
        lineage = cat.lineage(name, shown)
        if lineage is None:
            out.print("lineage: none recorded (written outside clap)")
            return
        out.print(f"lineage: producer {lineage.producer}, code {lineage.code_version}, config {lineage.config_hash}")
        out.print(f"  partition {dict(lineage.partition)}; content key {lineage.content_key[:16]}")
        for key, value in dict(lineage.inputs).items():
            out.print(f"  input {key}: {value}")
        for key, value in dict(lineage.instruction_hashes).items():
            out.print(f"  instructions {key}: {value}")
        for key, value in dict(lineage.extra).items():
            out.print(f"  {key}: {value}")


@app.command("history")
@cli_errors
def catalog_history(name: str, catalog: str = CatalogOpt) -> None:
    """Every committed version of a table, newest first, with its lineage."""
    cat = Catalog(catalog)
    cat.table_uri(name)
    records = cat.history(name)
    if not records:
        out.print(f"{name}: not written yet")
        return
    table = Table(title=f"history of {name}")
    for col in ("version", "committed (UTC)", "mode", "replaced", "rows added", "producer", "code", "config"):
        table.add_column(col)
    for r in records:
        lin = r.lineage
        table.add_row(str(r.version), r.timestamp.strftime("%Y-%m-%d %H:%M:%S"), r.mode,
                      r.predicate or "-", "-" if r.rows_added is None else f"{r.rows_added:,}",
                      lin.producer if lin else "-", lin.code_version if lin else "-", lin.config_hash if lin else "-")
    out.print(table)


@app.command("export")
@cli_errors
def catalog_export(name: str, out_file: Path = typer.Option(..., "--out", help="Parquet file to write."),
                   version: Optional[int] = typer.Option(None, "--version"), catalog: str = CatalogOpt) -> None:
    """Write one version of a table as a plain Parquet file."""
    rows = Catalog(catalog).export(name, out_file, version)
    out.print(f"wrote {rows:,} rows of {name} to {out_file}")
