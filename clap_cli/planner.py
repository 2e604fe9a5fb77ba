"""``clap planner train|predict|diagnose``: the frozen planner."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table
from clap_cli.console import cli_errors, out, quiet_prefect
from clap_cli.options import BackboneOpt, CatalogOpt, FindBackboneOpt, FrontSizeOpt, ModelDirOpt, SideSizeOpt
from clap_cli.resolve import check_backbone, planner_of, vlm_only, vlm_settings, world_files

app = typer.Typer(help="The frozen reference planner.", no_args_is_help=True)


@app.command("train")
@cli_errors
def planner_train(world: Path = typer.Option(..., "--world", help="World folder (for the map's scene words)."),
                  catalog: str = CatalogOpt, backbone: str = BackboneOpt, model_dir: Optional[Path] = ModelDirOpt,
                  decoder: Optional[Path] = typer.Option(None, "--decoder", help="A trajectory decoder's safetensors "
                                                         "to use instead of training one (VLM backbones)."),
                  front_size: Optional[str] = FrontSizeOpt, side_size: Optional[str] = SideSizeOpt,
                  epochs: Optional[int] = typer.Option(None, "--epochs", help="Decoder epochs (VLM backbones).")) -> None:
    """Pretrain the reference planner on the ingested `pretrain` split, then freeze it; or freeze a VLM from a local
    folder and train only its trajectory decoder on the world's cameras."""
    geofence, _ = world_files(world)
    folder = check_backbone(backbone, model_dir)
    vlm_only(folder, decoder=decoder, front_size=front_size, side_size=side_size, epochs=epochs)
    quiet_prefect()
    if folder is None:
        from flows.planner import pretrain_flow

        ref = pretrain_flow(catalog, geofence)
    else:
        from flows.planner import vlm_planner_flow

        ref = vlm_planner_flow(catalog, backbone, folder, vlm_settings(front_size, side_size, epochs),
                               None if decoder is None else str(decoder.resolve()))
    out.print(f"planner {ref.backbone_hash} ({ref.kind}): {ref.weights_path}"
              + (f", VLM from {ref.model_dir}" if ref.model_dir else ""))


@app.command("predict")
@cli_errors
def planner_predict(split: list[str] = typer.Option(["pretrain", "trainval", "test"], "--split"),
                    planner: Optional[str] = typer.Option(None, "--planner", help="Backbone hash (default: newest)."),
                    backbone: Optional[str] = FindBackboneOpt, model_dir: Optional[Path] = ModelDirOpt,
                    catalog: str = CatalogOpt) -> None:
    """Frozen-planner and constant-velocity predictions with ADE/FDE for every sample of the splits."""
    ref = planner_of(catalog, planner, backbone, model_dir)
    quiet_prefect()
    from flows.planner import predict_flow

    versions = predict_flow(catalog, ref, tuple(split))
    out.print("predictions: " + ", ".join(f"{s} v{v}" for s, v in versions.items()))


@app.command("diagnose")
@cli_errors
def planner_diagnose(world: Path = typer.Option(..., "--world", help="World folder (its oracle labels)."),
                     planner: Optional[str] = typer.Option(None, "--planner"), catalog: str = CatalogOpt,
                     backbone: Optional[str] = FindBackboneOpt, model_dir: Optional[Path] = ModelDirOpt,
                     as_json: bool = typer.Option(False, "--json", help="Print the metrics as JSON.")) -> None:
    """The frozen planner as a target for CLAP, on the scenario roadblocks' test frames: the hard / normal gap,
    constant velocity, a roadblock probe and the fine-tuned upper bound."""
    geofence, oracle = world_files(world)
    ref = planner_of(catalog, planner, backbone, model_dir)
    quiet_prefect()
    from flows.planner import diagnose_flow

    print_diagnostics(diagnose_flow(catalog, ref, oracle, geofence), ref.backbone_hash, as_json)


def print_diagnostics(metrics: dict, backbone: str, as_json: bool = False) -> None:
    if as_json:
        import json

        print(json.dumps(metrics, sort_keys=True))
        return
    table = Table(title=f"frozen planner {backbone} on the test frames of the scenario roadblocks")
    for col in ("measure", "value", "goal"):
        table.add_column(col)
    m = metrics
    rows = [
        ("challenging ADE@4s (m)", f"{m['hard_ade']:.3f} ({m['n_hard']} frames)", ""),
        ("normal ADE@4s (m)", f"{m['normal_ade']:.3f} ({m['n_normal']} frames)", ""),
        ("  before / after the event", f"{m['normal_before_ade']:.3f} / {m['normal_after_ade']:.3f}", ""),
        ("challenging / normal", f"{m['hard_over_normal']:.2f}x", ">= 2x"),
        ("constant velocity: challenging / normal", f"{m['cv_hard_ade']:.3f} / {m['cv_normal_ade']:.3f}",
         "planner < CV on normal"),
        ("roadblock probe on pooled visual rows", f"{m['probe_accuracy']:.1%}", ">= 90%"),
        ("fine-tuned upper bound: challenging ADE", "not measured (the backbone's weights are never trained)"
         if m["finetune_hard_ade"] is None else f"{m['finetune_hard_ade']:.3f} ({-m['finetune_hard_reduction']:+.0%})",
         ">= 40% lower"),
    ]
    for r in rows:
        table.add_row(*r)
    out.print(table)
