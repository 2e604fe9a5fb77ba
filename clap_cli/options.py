"""The options several commands share, defined once so their flags and help read the same everywhere."""

from __future__ import annotations

import typer

from clap.catalog import DEFAULT_ROOT
from clap.methods.registry import DEMO_METHODS

CatalogOpt = typer.Option(DEFAULT_ROOT, "--catalog", help="Catalog root URI (local path or object-store URI).")

BackboneOpt = typer.Option("reference", "--backbone", help="reference (trained here), qwen2_5_vl or qwen3_vl "
                                                              "(a frozen VLM read from --model-dir).")
ModelDirOpt = typer.Option(None, "--model-dir", help="Local folder of a saved Hugging Face VLM (weights, tokenizer, "
                                                     "image processor); nothing is downloaded.")
FindBackboneOpt = typer.Option(None, "--backbone", help="Use the newest planner of this kind (default: the newest).")
FrontSizeOpt = typer.Option(None, "--front-size", help="VLM input size of CAM_F0 as HxW, multiples of the vision "
                                                       "tower's patch x merge (default 8 x 16 of them: 224x448 for "
                                                       "Qwen2.5-VL, 256x512 for Qwen3-VL).")
SideSizeOpt = typer.Option(None, "--side-size", help="VLM input size of CAM_L0/R0/B0 as HxW (default 4 x 8 of them).")

DemoMethodsOpt = typer.Option("demo", "--methods",
                              help=f"Comma-separated methods, or a list: demo ({', '.join(DEMO_METHODS)}), default "
                                   "(clap, its ablations and the main baselines), all (every registered baseline and "
                                   "ablation: `make paper`).")


PartitionOpt = typer.Option("oracle", "--partition", help="The partition source prompts train on: oracle (the "
                            "synthetic world's), or a labeler's (`clap partition build --labels SOURCE`).")
EvalPartitionOpt = typer.Option(None, "--eval-partition", help="The source of the held-out frames' labels "
                                "(default: the --partition source).")
