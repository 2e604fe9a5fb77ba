"""``clap prompts train``: per-roadblock prompts, one cached job per roadblock x method x seed."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from clap_cli.console import cli_errors, out, quiet_prefect
from clap_cli.options import CatalogOpt, EvalPartitionOpt, FindBackboneOpt, ModelDirOpt, PartitionOpt
from clap_cli.resolve import label_partition_version, planner_of, prompts_record, world_files

app = typer.Typer(help="Train per-roadblock prompts (CLAP and its baselines) and evaluate them.",
                  no_args_is_help=True)


@app.command("train")
@cli_errors
def prompts_train(world: Path = typer.Option(..., "--world", help="World folder (oracle labels, map)."),
                  catalog: str = CatalogOpt,
                  methods: Optional[str] = typer.Option(None, "--methods", help="Comma-separated methods "
                                                        "(clap/methods/registry.py lists them all), or a list: demo, "
                                                        "default, all (default: the settings file's, else demo)."),
                  seeds: Optional[int] = typer.Option(None, "--seeds", help="Seeds 0..N-1 per trained method "
                                                      "(default: the settings file's, else 1)."),
                  protocol: Optional[str] = typer.Option(None, "--protocol",
                                                         help="test (train on trainval, evaluate on test) or "
                                                              "validation (train on the validation split's train "
                                                              "role, evaluate on its held-out traversal)."),
                  planner: Optional[str] = typer.Option(None, "--planner", help="Backbone hash (default: newest)."),
                  backbone: Optional[str] = FindBackboneOpt, model_dir: Optional[Path] = ModelDirOpt,
                  settings_file: Optional[Path] = typer.Option(None, "--settings", help="A YAML file with a "
                                                               "`prompts:` section, as refresh.yaml has (methods, "
                                                               "seeds, protocol, settings, eval_views); the flags "
                                                               "here override it."),
                  stage1_epochs: Optional[int] = typer.Option(None, "--stage1-epochs"),
                  stage2_epochs: Optional[int] = typer.Option(None, "--stage2-epochs"),
                  partition: str = PartitionOpt, eval_partition: Optional[str] = EvalPartitionOpt,
                  eval_views: Optional[str] = typer.Option(None, "--eval-views", help="The pixels held-out frames "
                                                           "are evaluated in, comma-separated: clear (the default), "
                                                           "rain/edited, dusk/edited (`clap augment`), rain/world, "
                                                           "dusk/world (`clap world render-weather`). Shifted views "
                                                           "go to frozen and the *_aug pairs (Table 3).")) -> None:
    """One cached job per roadblock x method x seed: train, evaluate on held-out frames, commit both tables."""
    geofence, oracle = world_files(world)
    prompts = prompts_record(settings_file, methods=methods, seeds=seeds, protocol=protocol, eval_views=eval_views,
                             stage1_epochs=stage1_epochs, stage2_epochs=stage2_epochs)
    ref = planner_of(catalog, planner, backbone, model_dir)
    quiet_prefect()
    from flows.train import clap_flow

    from clap.sim.world import drivable_area

    run = clap_flow(catalog, ref, oracle, geofence, prompts.methods, tuple(range(prompts.seeds)), prompts.settings,
                    prompts.protocol, labels=partition, eval_labels=eval_partition,
                    label_partition_version=label_partition_version(catalog, partition, eval_partition),
                    eval_views=prompts.eval_views or ("clear",), drivable_area=drivable_area(world))
    out.print(f"{len(run.job_states)} jobs ({run.trained} trained, {len(run.job_states) - run.trained} cached); "
              f"committed {', '.join(run.commit.written) or 'nothing new'}")
