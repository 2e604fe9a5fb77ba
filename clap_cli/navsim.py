"""``clap navsim sample|fit-traces``: NAVSIM-format helpers."""

from __future__ import annotations

from pathlib import Path

import typer

from clap.catalog import Catalog
from clap_cli.console import cli_errors, out
from clap_cli.options import CatalogOpt

app = typer.Typer(help="NAVSIM-format helpers.", no_args_is_help=True)


@app.command("sample")
@cli_errors
def navsim_sample(out_dir: Path = typer.Option(..., "--out", help="Folder to write the sample into.")) -> None:
    """Write the small NAVSIM-format sample (3 logs, geofence, tiny JPEGs) that the demo and tests use."""
    from clap.navsim.sample import write_sample

    sample = write_sample(out_dir)
    out.print(f"wrote {len(sample.log_names)} logs of split {sample.split} under {out_dir}; geofence {sample.geofence}")


@app.command("fit-traces")
@cli_errors
def navsim_fit_traces(
    catalog: str = CatalogOpt,
    split: str = typer.Option(..., "--split", help="Split whose ingested frames to cluster, e.g. trainval."),
    out_file: Path = typer.Option(..., "--out", help="JSON file to write the trace-cluster model to."),
    extent: float = typer.Option(90.0, "--extent", help="Length of a road piece along the road, metres."),
) -> None:
    """Fit the trace-cluster roadblock strategy on a split's frames (position and heading) and save the model."""
    from clap.navsim.trace_cluster import (TraceClusterSettings, adjusted_rand_against, fit_trace_clusters,
                                           read_trace_frames)

    settings = TraceClusterSettings(extent_m=extent)
    frames = read_trace_frames(Catalog(catalog), split)
    model = fit_trace_clusters(frames["x"].to_numpy(), frames["y"].to_numpy(), frames["heading"].to_numpy(), settings)
    model.save(out_file)
    out.print(f"{model.n_clusters} trace clusters from {len(frames):,} frames of {split} "
              f"(extent {extent:g} m): {out_file}")
    with_roadblock = int(frames["roadblock_id"].notna().sum())
    if with_roadblock:
        ari = adjusted_rand_against(model, frames)
        out.print(f"adjusted Rand index against the ingested roadblock_id: {ari:.3f} "
                  f"({with_roadblock:,} frames with a roadblock, {frames['roadblock_id'].nunique()} roadblocks)")
    else:
        out.print("no frame has a roadblock_id (ingested without a geofence?): no adjusted Rand index")
