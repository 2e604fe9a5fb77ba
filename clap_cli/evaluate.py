"""``clap evaluate``: the evaluation report, or its means as JSON."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from clap.catalog import Catalog
from clap.methods.registry import PRODUCT_METHOD
from clap_cli.console import cli_errors, out
from clap_cli.options import CatalogOpt, EvalPartitionOpt, FindBackboneOpt, ModelDirOpt, PartitionOpt
from clap_cli.resolve import planner_of

app = typer.Typer()


@app.command("evaluate")
@cli_errors
def evaluate(catalog: str = CatalogOpt,
             out_dir: Optional[Path] = typer.Option(None, "--out", help="Report folder (default: CATALOG/../report)."),
             split: str = typer.Option("test", "--split", help="test, or val for the validation split."),
             planner: Optional[str] = typer.Option(None, "--planner", help="Backbone hash (default: newest rows)."),
             backbone: Optional[str] = FindBackboneOpt, model_dir: Optional[Path] = ModelDirOpt,
             figure_method: Optional[str] = typer.Option(
                 None, "--figure-method", help=f"Method drawn in blue (default: {PRODUCT_METHOD} where trained, "
                 "else the first trained prompt method)."),
             as_json: bool = typer.Option(False, "--json", help="Print the mean over seeds per method as JSON."),
             partition: str = PartitionOpt, eval_partition: Optional[str] = EvalPartitionOpt) -> None:
    """The evaluation report (Markdown + PNG): Table 1, the ablation, merged vs per-roadblock, figures."""
    from clap.evaluate.summary import gate_rates, method_means, read_evaluation

    cat = Catalog(catalog)
    ref = planner_of(catalog, planner, backbone, model_dir) if (backbone or model_dir) else None
    planner = ref.backbone_hash if ref is not None else planner
    if as_json:
        import json

        df = read_evaluation(cat, split, planner, partition, eval_partition)
        means = method_means(df)
        keys = ("hard", "normal", "overall", "collision_rate", "hard_collision_rate", "nc", "dac", "ep", "ttc",
                "comfort", "pdm", "n_scored")
        # NaN (a sub-score no frame had) is not JSON: null
        print(json.dumps({"methods": {m: {k: (None if isinstance(v[k], float) and v[k] != v[k] else v[k])
                                          for k in keys} for m, v in means.items()},
                          "gates": gate_rates(df)}))
        return
    from clap.evaluate.report import write_evaluation_report

    target = out_dir or Path(catalog).resolve().parent / "report"
    report = write_evaluation_report(cat, target, split, planner, figure_method,
                                     model_dir=ref.model_dir if ref is not None else None, labels=partition,
                                     eval_labels=eval_partition)
    print_means(report.means, split)
    out.print(f"report: {report.markdown}")


def print_means(means: dict, split: str = "test", world: str | None = None) -> None:
    from clap.evaluate.summary import relative

    where = f" of world {world}" if world else ""
    table = Table(title=f"ADE@4s on the {split} frames of the scenario roadblocks{where} (mean over seeds)")
    for col in ("method", "hard", "vs frozen", "normal", "vs frozen", "overall", "collisions", "PDM", "seeds"):
        table.add_column(col)
    ref = means.get("frozen")

    def share(x) -> str:  # a safety figure no frame had (no annotations): a dash
        return f"{x:.1%}" if isinstance(x, float) and x == x else "-"

    for m, v in means.items():
        pdm = v.get("pdm", float("nan"))
        table.add_row(m, f"{v['hard']:.3f}", relative(v["hard"], ref["hard"]) if ref else "-", f"{v['normal']:.3f}",
                      relative(v["normal"], ref["normal"]) if ref else "-", f"{v['overall']:.3f}",
                      share(v.get("collision_rate")), f"{pdm:.3f}" if pdm == pdm else "-", str(v["n_seeds"]))
    out.print(table)
