"""``clap label`` and ``clap partition build|report``: the commands of the partition pipeline.

Flows are imported inside the commands, so ``--help`` starts without
loading Prefect.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from clap.catalog import Catalog
from clap.errors import ClapError
from clap_cli.console import cli_errors, out, quiet_prefect
from clap_cli.options import CatalogOpt
from clap_cli.resolve import planner_of


SPLITS = ("trainval", "test")


def _label_spec(labeler: str | None, mode: str, model: str | None, image_size: str, structured: str,
                concurrency: int | None, rpm: float | None):
    import dataclasses

    from clap.labeling.labelers import LabelerSpec, default_labeler
    from clap.labeling.settings import LabelSettings, parse_size

    width, height = parse_size(image_size)
    settings = LabelSettings(image_width=width, image_height=height, mode=mode, structured=structured)
    changes = {k: v for k, v in (("model", model), ("max_concurrency", concurrency),
                                 ("requests_per_minute", rpm)) if v is not None}
    settings = dataclasses.replace(settings, **changes)
    return LabelerSpec(labeler or default_labeler(), settings)


def _money(x: float) -> str:
    return f"${x:,.2f}" if x >= 1 else f"${x:.4f}"


def print_plan(out, plan, spec, dry_run: bool) -> None:
    p = plan.plan
    table = Table(title=f"labeling plan: {spec.kind} ({plan.model}), {spec.settings.mode}, "
                        f"{spec.settings.image_width}x{spec.settings.image_height}")
    for col in ("routes", "count", "input tokens", "output tokens", "dollars"):
        table.add_column(col)
    rows = [("to send", len(p.send), plan.to_send), ("skipped by triage", len(p.triaged), plan.saved_by_triage),
            ("cached (unchanged)", len(p.cached), plan.saved_by_cache)]
    for name, n, est in rows:
        dollars = _money(est.dollars) if spec.kind == "claude" else "-"
        table.add_row(name, f"{n:,}", f"{est.input_tokens:,}", f"{est.output_tokens:,}", dollars)
    out.print(table)
    if spec.kind == "claude":
        cached = "with the prefix cached" if plan.to_send.prefix_cached else \
            "with the prefix uncached (shorter than the API caches)"
        out.print(f"to send: {_money(plan.to_send.dollars)} in {spec.settings.mode} mode {cached} "
                  f"({_money(plan.to_send.dollars_sync_uncached)} sent one by one without a cache); triage saves "
                  f"{len(p.triaged):,} requests and {_money(plan.saved_by_triage.dollars)}")
    if dry_run:
        out.print("dry run: nothing was sent")


app = typer.Typer()

partition_app = typer.Typer(help="Build the challenging/normal partition from a labeler's segments.",
                            no_args_is_help=True)
app.add_typer(partition_app, name="partition")


@app.command("label")
@cli_errors
def label(catalog: str = CatalogOpt,
          labeler: Optional[str] = typer.Option(None, "--labeler", help="claude or kinematic (default: claude "
                                                "when ANTHROPIC_API_KEY is set, else kinematic)."),
          mode: str = typer.Option("sync", "--mode", help="sync (bounded concurrency) or batch (Message "
                                   "Batches API, half price, resumable)."),
          model: Optional[str] = typer.Option(None, "--model", help="Claude model id."),
          image_size: str = typer.Option("800x450", "--image-size", help="Front-camera size sent, WxH."),
          structured: str = typer.Option("tool", "--structured", help="tool (strict tool, forced choice) or "
                                         "output_config (JSON-schema output)."),
          budget_usd: Optional[float] = typer.Option(None, "--budget-usd", help="Dollars this run may spend: "
                                                     "batch mode reserves each request's estimate before it "
                                                     "submits it; sync mode stops sending once it is spent."),
          dry_run: bool = typer.Option(False, "--dry-run", help="Print requests, tokens and dollars; send "
                                       "nothing."),
          map_file: Optional[Path] = typer.Option(None, "--map", help="Geofence GeoJSON whose properties "
                                                  "give the map context (intersection, lanes, road type)."),
          planner: Optional[str] = typer.Option(None, "--planner", help="Backbone hash whose ADE triages "
                                                "(default: newest)."),
          concurrency: Optional[int] = typer.Option(None, "--concurrency", help="Requests in flight (sync)."),
          rpm: Optional[float] = typer.Option(None, "--rpm", help="Requests per minute (sync).")) -> None:
    """Label every route of trainval and test with decision segments (cached, triaged, budgeted)."""
    spec = _label_spec(labeler, mode, model, image_size, structured, concurrency, rpm)
    if budget_usd is not None and budget_usd < 0:
        raise ClapError(f"--budget-usd {budget_usd}: expected a number of dollars >= 0")
    ref = planner_of(catalog, planner, None, None)
    map_arg = str(map_file) if map_file is not None else None
    if map_file is not None and not map_file.is_file():
        raise ClapError(f"--map {map_file} is not a file")
    quiet_prefect()
    if dry_run:
        from flows.label import label_plan_flow

        plan = label_plan_flow(catalog, spec, ref.backbone_hash, SPLITS, map_arg)
        print_plan(out, plan, spec, True)
        return
    from flows.label import label_flow

    run = label_flow(catalog, spec, ref.backbone_hash, SPLITS, map_arg, budget_usd)
    print_plan(out, run.plan, spec, False)
    p = run.plan.plan
    out.print(f"routes: {run.plan.n_routes:,}; sent {run.sent:,}, skipped by triage {len(p.triaged):,}, "
              f"cached {len(p.cached):,}, flagged {run.flagged:,}, failed (sent again next run) {run.failed:,}; "
              f"spent {_money(run.dollars)}"
              + (f"; {run.resumed:,} answered by batches an earlier run left pending" if run.resumed else "")
              + (f"; {run.recovered:,} answers an earlier run journaled committed now" if run.recovered else ""))
    if run.budget_stopped:
        out.print(f"[yellow]budget reached[/yellow]: {run.budget_stopped:,} of {len(p.send):,} routes to send were "
                  f"not sent (--budget-usd {budget_usd}); rerun with a larger budget to go on")


@partition_app.command("build")
@cli_errors
def partition_build(catalog: str = CatalogOpt,
                    labels: str = typer.Option("kinematic", "--labels", help="The labeler whose segments "
                                               "become the partition (claude or kinematic)."),
                    delta: float = typer.Option(0.5, "--delta", help="Keep a segment iff its mean ADE exceeds "
                                                "its route's by this many metres."),
                    planner: Optional[str] = typer.Option(None, "--planner", help="Backbone hash (default: "
                                                          "newest).")) -> None:
    """Empirical validation, spatial coherence and fine labels: the `partition` rows of source LABELS."""
    from clap.partition.settings import PartitionSettings

    settings = PartitionSettings(delta=delta)
    ref = planner_of(catalog, planner, None, None)
    quiet_prefect()
    from flows.partition import partition_flow

    build = partition_flow(catalog, labels, ref.backbone_hash, settings)
    if not build.rebuilt:
        out.print(f"partition {labels}: unchanged (v{build.version})")
        return
    c = build.counts
    out.print(f"partition {labels} v{build.version}: {c['frames']:,} frames, {c['proposed']:,} proposed by the "
              f"labeler, {c['removed_validation']:,} removed by validation, {c['removed_coherence']:,} by "
              f"coherence: {c['challenging']:,} challenging")
    if c.get("unlabelled_routes"):
        out.print(f"[yellow]{c['unlabelled_routes']:,} routes have no labels yet[/yellow] (flagged, refused, "
                  f"failed or not sent): their frames are left out of the partition; `clap label --labeler "
                  f"{labels}` sends what can be sent")


@partition_app.command("report")
@cli_errors
def partition_report(catalog: str = CatalogOpt,
                     labels: str = typer.Option("kinematic", "--labels", help="The partition source to report."),
                     reference: str = typer.Option("oracle", "--reference", help="The source to compare with."),
                     world: Optional[Path] = typer.Option(None, "--world", help="A synthetic world: its oracle "
                                                          "labels become the oracle partition first."),
                     as_json: bool = typer.Option(False, "--json", help="Print JSON.")) -> None:
    """Precision and recall of the challenging frames against a reference, per roadblock; frames per step."""
    from clap.partition.quality import partition_report as build_report

    cat = Catalog(catalog)
    if world is not None:
        from clap.partition.oracle import write_oracle_partition

        oracle = world / "oracle" / "labels.parquet"
        if not oracle.is_file():
            raise ClapError(f"--world {world}: no oracle/labels.parquet; is it a synthetic world?")
        write_oracle_partition(cat, oracle, "clap_cli.labeling")  # idempotent: unchanged labels write nothing
    report = build_report(cat, labels, reference)
    if as_json:
        print(json.dumps(report.as_json()))
        return
    print_partition_report(out, report)


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def print_partition_report(out, report) -> None:
    out.print(f"partition {report.source}: {report.proposed_frames:,} frames proposed by the labeler; "
              + ", ".join(f"{step} {n:,}" for step, n in report.steps.items()))
    if report.reference is None:
        out.print("no reference partition to compare with (the oracle's is built by `clap prompts train`)")
        return
    table = Table(title=f"challenging frames of {report.source} against {report.reference}")
    for col in ("roadblock", "frames", f"{report.reference} hard", f"{report.source} hard", "both", "precision",
                "recall"):
        table.add_column(col)
    for a in report.rows:
        table.add_row(a.roadblock_id, f"{a.frames:,}", f"{a.reference_challenging:,}", f"{a.challenging:,}",
                      f"{a.true_positives:,}", _pct(a.precision), _pct(a.recall))
    out.print(table)
    out.print(f"challenging frames in roadblocks {report.reference} does not label: "
              f"{report.challenging_outside_reference:,}")
    if report.stages:
        out.print("overall, step by step: " + "; ".join(
            f"{name} {a.challenging:,} frames (precision {_pct(a.precision)}, recall {_pct(a.recall)})"
            for name, a in report.stages))
