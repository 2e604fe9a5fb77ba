"""``clap prompts promote | rollback | current | history``: which prompt pair each roadblock uses (clap/promote/)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from clap.methods.registry import PRODUCT_METHOD
from clap_cli.console import cli_errors, out, quiet_prefect
from clap_cli.options import CatalogOpt
from clap_cli.resolve import planner_of


def _fmt(x) -> str:
    try:
        return "-" if x is None or x != x else f"{x:.3f}"
    except TypeError:
        return "-"


app = typer.Typer()


@app.command("promote")
@cli_errors
def promote(catalog: str = CatalogOpt,
            method: str = typer.Option(PRODUCT_METHOD, "--method", help="The trained method whose pairs are candidates."),
            seed: int = typer.Option(0, "--seed", help="Its prompt-training seed."),
            protocol: str = typer.Option("test", "--protocol", help="The protocol the pairs trained under; its "
                                         "held-out frames judge them (test: the test split, validation: the "
                                         "held-out traversal)."),
            partition: str = typer.Option("oracle", "--partition", help="The partition source they trained on."),
            roadblocks: Optional[str] = typer.Option(None, "--roadblocks", help="Comma-separated (default: all)."),
            min_gain: float = typer.Option(0.0, "--min-gain", help="Hard ADE must fall by more than this share."),
            tolerance: float = typer.Option(0.02, "--normal-tolerance", help="Normal ADE may rise at most this "
                                            "share."),
            backbone_hash: Optional[str] = typer.Option(None, "--planner", help="Planner hash (default newest)."),
            backbone: Optional[str] = typer.Option(None, "--backbone", help="Newest planner of this kind."),
            model_dir: Optional[Path] = typer.Option(None, "--model-dir", help="The VLM's local folder."),
            dry_run: bool = typer.Option(False, "--dry-run", help="Decide and print; record nothing.")) -> None:
    """Replace each roadblock's current pair by the candidate where it beats it on held-out hard frames
    without a normal-frame regression beyond the tolerance; every decision is recorded with its numbers."""
    from clap.errors import ClapError
    from clap.promote.rule import PromotionRule

    if protocol not in ("test", "validation"):
        raise ClapError(f"--protocol {protocol!r}: expected test or validation")
    rule = PromotionRule(min_gain=min_gain, normal_tolerance=tolerance)
    planner = planner_of(catalog, backbone_hash, backbone, model_dir)
    chosen = tuple(r.strip() for r in roadblocks.split(",") if r.strip()) if roadblocks else None
    quiet_prefect()
    from flows.promote import promote_flow

    run = promote_flow(catalog, planner, method, seed, protocol, partition, rule, chosen, dry_run)  # type: ignore[arg-type]
    table = Table(title=f"promotion of {method} seed {seed} ({protocol} protocol) on planner "
                        f"{planner.backbone_hash}")
    for col in ("roadblock", "outcome", "candidate hard", "current hard", "candidate normal", "current normal",
                "reason"):
        table.add_column(col, overflow="fold")
    for d in run.decisions:
        table.add_row(d.roadblock_id, d.outcome, _fmt(d.candidate_hard_ade), _fmt(d.incumbent_hard_ade),
                      _fmt(d.candidate_normal_ade), _fmt(d.incumbent_normal_ade), d.reason)
    out.print(table)
    promoted = sum(d.outcome == "promoted" for d in run.decisions)
    where = ("dry run: nothing recorded" if dry_run else
             f"prompt_registry v{run.version}" if run.version is not None else "nothing to decide")
    out.print(f"{promoted} promoted, {len(run.decisions) - promoted} kept their current pair; {where}")


@app.command("rollback")
@cli_errors
def rollback_cmd(roadblock: str = typer.Option(..., "--roadblock", help="The roadblock to roll back."),
                 catalog: str = CatalogOpt,
                 backbone_hash: Optional[str] = typer.Option(None, "--planner", help="Planner hash (default "
                                                             "newest)."),
                 backbone: Optional[str] = typer.Option(None, "--backbone", help="Newest planner of this kind.")
                 ) -> None:
    """Put back the pair that was current before the roadblock's last promotion still in effect."""
    planner = planner_of(catalog, backbone_hash, backbone, None)
    quiet_prefect()
    from flows.promote import rollback_flow

    run = rollback_flow(catalog, planner.backbone_hash, roadblock)
    out.print(f"{roadblock}: {run.decisions[0].reason}; prompt_registry v{run.version}")


@app.command("current")
@cli_errors
def current(catalog: str = CatalogOpt,
            backbone_hash: Optional[str] = typer.Option(None, "--planner", help="Only this planner's."),
            as_json: bool = typer.Option(False, "--json", help="Print JSON.")) -> None:
    """The pair each roadblock uses now (roadblocks never promoted run the frozen planner)."""
    from clap.catalog import Catalog
    from clap.promote.registry import current_rows

    rows = current_rows(Catalog(catalog), backbone_hash)
    if as_json:  # strict JSON: pandas' NaN (a frozen roadblock's seed, path, score) becomes null
        records = [{k: (None if isinstance(v, float) and v != v else v) for k, v in r.items()}
                   for r in rows.astype(object).to_dict(orient="records")]
        print(json.dumps(records, default=str, indent=1, allow_nan=False))
        return
    if rows.empty:
        out.print("no promotion recorded yet: every roadblock runs the frozen planner")
        return
    table = Table(title="current prompt pairs (prompt_registry)")
    for col in ("roadblock", "planner", "current", "since", "by", "hard ADE then", "decisions"):
        table.add_column(col, overflow="fold")
    for r in rows.itertuples(index=False):
        table.add_row(r.roadblock_id, r.backbone_hash, r.current, str(r.since), r.by, _fmt(r.hard_ade),
                      str(r.decisions))
    out.print(table)


@app.command("history")
@cli_errors
def history_cmd(catalog: str = CatalogOpt,
                roadblock: Optional[str] = typer.Option(None, "--roadblock", help="Only this roadblock's.")) -> None:
    """Every promotion decision and rollback, oldest first, with its numbers."""
    from clap.catalog import Catalog
    from clap.promote.decisions import history
    from clap.promote.registry import pair_of

    rows = history(Catalog(catalog), None, roadblock)
    table = Table(title="prompt_registry")
    for col in ("#", "when", "roadblock", "action", "outcome", "candidate", "cand. hard", "current hard",
                "reason"):
        table.add_column(col, overflow="fold")
    for r in rows.itertuples(index=False):
        table.add_row(str(r.sequence), str(r.decided_at), r.roadblock_id, r.action, r.outcome,
                      pair_of(r, "candidate").label(),
                      _fmt(r.candidate_hard_ade), _fmt(r.incumbent_hard_ade), r.reason)
    out.print(table)
