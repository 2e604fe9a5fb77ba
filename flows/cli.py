"""The ``clap`` command line: the outermost layer, over the library and the flows.

It lives beside the flows it launches because ``clap/`` may not import Prefect.
Flows are imported inside the commands that run them, so ``clap catalog ...``
and ``--help`` start without loading Prefect.
"""

from __future__ import annotations

import functools
import os
import sys
import tempfile
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from clap.catalog import DEFAULT_ROOT, Catalog
from clap.errors import ClapError

app = typer.Typer(help="CLAP pipeline: NAVSIM ingestion, labeling, prompt training and evaluation.",
                  no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False)
catalog_app = typer.Typer(help="Inspect the versioned data catalog.", no_args_is_help=True)
navsim_app = typer.Typer(help="NAVSIM-format helpers.", no_args_is_help=True)
app.add_typer(catalog_app, name="catalog")
app.add_typer(navsim_app, name="navsim")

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
_state = {"debug": False}

CatalogOpt = typer.Option(DEFAULT_ROOT, "--catalog", help="Catalog root URI (local path or object-store URI).")


@app.callback()
def _main(debug: bool = typer.Option(False, "--debug", help="Show tracebacks and Prefect's logs.")) -> None:
    _state["debug"] = debug


def cli_errors(fn):
    """One clear line and a non-zero exit for any failure; the traceback only with --debug."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort):
            raise
        except ClapError as exc:
            if _state["debug"]:
                raise
            err.print(f"[red]error:[/red] {exc}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except Exception as exc:  # a bug or an infrastructure failure: still one line
            if _state["debug"]:
                raise
            err.print(f"[red]error:[/red] {type(exc).__name__}: {exc} (rerun with --debug for the traceback)",
                      highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None

    return wrapper


def _quiet_prefect() -> None:
    """Prefect settings for an interactive run; set before Prefect is imported."""
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    if not _state["debug"]:
        os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
        os.environ.setdefault("PREFECT_LOGGING_LOGGERS_PREFECT_LEVEL", "WARNING")


# ------------------------------------------------------------------ catalog
@catalog_app.command("list")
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


@catalog_app.command("show")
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
        for key, value in dict(lineage.prompt_hashes).items():
            out.print(f"  prompt {key}: {value}")
        for key, value in dict(lineage.extra).items():
            out.print(f"  {key}: {value}")


@catalog_app.command("history")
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


@catalog_app.command("export")
@cli_errors
def catalog_export(name: str, out_file: Path = typer.Option(..., "--out", help="Parquet file to write."),
                   version: Optional[int] = typer.Option(None, "--version"), catalog: str = CatalogOpt) -> None:
    """Write one version of a table as a plain Parquet file."""
    rows = Catalog(catalog).export(name, out_file, version)
    out.print(f"wrote {rows:,} rows of {name} to {out_file}")


# ------------------------------------------------------------------- ingest
@app.command("ingest")
@cli_errors
def ingest(
    navsim_root: Path = typer.Option(..., "--navsim-root", help="Folder holding navsim_logs/ and sensor_blobs/."),
    split: str = typer.Option(..., "--split", help="Split folder name, e.g. trainval, test, mini."),
    roadblocks: Optional[Path] = typer.Option(None, "--roadblocks", help="GeoJSON geofence; without it the NAVSIM route is the roadblock."),
    catalog: str = CatalogOpt,
    trusted_pickle: bool = typer.Option(False, "--trusted-pickle", help="Allow any Python object in log pickles (files you made only)."),
) -> None:
    """Ingest one split of NAVSIM logs into frames, samples, routes and quarantine."""
    run_ingest(navsim_root, split, roadblocks, catalog, trusted_pickle)


def run_ingest(navsim_root: Path, split: str, roadblocks: Path | None, catalog: str, trusted_pickle: bool = False):
    from clap.navsim.settings import IngestSettings

    settings = IngestSettings(
        split=split,
        strategy="geofence" if roadblocks else "navsim-route",
        geofence=str(roadblocks.resolve()) if roadblocks else None,
        trusted_pickle=trusted_pickle,
    )
    if not navsim_root.is_dir():
        raise ClapError(f"--navsim-root {navsim_root} is not a directory")
    _quiet_prefect()
    from flows.ingest import ingest_flow

    run = ingest_flow(str(navsim_root.resolve()), settings, catalog)
    c = run.commit
    out.print(
        f"ingested {split}: {c.n_logs} logs ({run.cached} cached, {c.n_logs - run.cached} read), "
        f"{c.n_frames:,} of {c.n_raw_frames:,} frames, {c.n_samples:,} samples, {c.n_routes:,} routes, "
        f"{c.n_quarantined:,} quarantined"
    )
    out.print("tables: " + ", ".join(f"{t} v{v}" for t, v in c.versions.items())
              + ("" if c.written else " (unchanged: nothing committed)"))
    if c.n_quarantined:
        import pyarrow.dataset as pads

        mine = Catalog(catalog).read_table(
            "quarantine", c.versions["quarantine"],
            filter=(pads.field("stage") == "ingest") & (pads.field("split") == split),
        ).to_pylist()
        for row in mine[:5]:
            out.print(f"  [yellow]quarantine[/yellow] {row['action']}: {row['reason']}", highlight=False, soft_wrap=True)
        if len(mine) > 5:
            out.print(f"  ... {len(mine) - 5} more: clap catalog export quarantine --out q.parquet")
    if c.n_frames == 0:
        raise ClapError(f"nothing could be ingested from {navsim_root}/navsim_logs/{split}; see the quarantine rows above")
    return run


# -------------------------------------------------------------------- navsim
@navsim_app.command("sample")
@cli_errors
def navsim_sample(out_dir: Path = typer.Option(..., "--out", help="Folder to write the sample into.")) -> None:
    """Write the small NAVSIM-format sample (3 logs, geofence, tiny JPEGs) that the demo and tests use."""
    from clap.navsim.sample import write_sample

    sample = write_sample(out_dir)
    out.print(f"wrote {len(sample.log_names)} logs of split {sample.split} under {out_dir}; geofence {sample.geofence}")


# ---------------------------------------------------------------------- demo
@app.command("demo")
@cli_errors
def demo(workdir: Path = typer.Option(Path("demo_data"), "--workdir", help="Where the sample and its catalog go."),
         ) -> None:
    """Run the main job on the embedded default: for now, ingest the NAVSIM sample and show the catalog."""
    from clap.navsim.sample import write_sample

    workdir.mkdir(parents=True, exist_ok=True)
    sample = write_sample(workdir / "navsim")
    catalog = str(workdir / "catalog")
    out.print(f"[bold]1/2[/bold] NAVSIM sample written to {sample.root}")
    run_ingest(sample.root, sample.split, sample.geofence, catalog)
    out.print("[bold]2/2[/bold] catalog summary")
    catalog_list(catalog)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
