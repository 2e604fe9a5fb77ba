"""``clap ingest``: one split of NAVSIM logs into the catalog."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from clap.catalog import Catalog
from clap.errors import ClapError
from clap_cli.console import cli_errors, out, quiet_prefect
from clap_cli.options import CatalogOpt

app = typer.Typer()


@app.command("ingest")
@cli_errors
def ingest(
    navsim_root: Path = typer.Option(..., "--navsim-root", help="Folder holding navsim_logs/ and sensor_blobs/."),
    split: str = typer.Option(..., "--split", help="Split folder name, e.g. trainval, test, mini."),
    roadblocks: Optional[Path] = typer.Option(None, "--roadblocks", help="The strategy's file: a GeoJSON geofence, "
                                              "or a trace-cluster model (`clap navsim fit-traces`)."),
    strategy: Optional[str] = typer.Option(None, "--strategy", help="geofence, navsim-route or trace-cluster "
                                           "(default: geofence with --roadblocks, else navsim-route)."),
    catalog: str = CatalogOpt,
    trusted_pickle: bool = typer.Option(False, "--trusted-pickle", help="Allow any Python object in log pickles (files you made only)."),
) -> None:
    """Ingest one split of NAVSIM logs into frames, samples, routes and quarantine."""
    run_ingest(navsim_root, split, roadblocks, catalog, trusted_pickle, strategy)


def run_ingest(navsim_root: Path, split: str, roadblocks: Path | None, catalog: str, trusted_pickle: bool = False,
               strategy: str | None = None):
    from clap.navsim.settings import IngestSettings

    settings = IngestSettings(
        split=split,
        strategy=strategy or ("geofence" if roadblocks else "navsim-route"),
        geofence=str(roadblocks.resolve()) if roadblocks else None,
        trusted_pickle=trusted_pickle,
    )
    if not navsim_root.is_dir():
        raise ClapError(f"--navsim-root {navsim_root} is not a directory")
    quiet_prefect()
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
