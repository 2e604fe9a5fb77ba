"""``clap prompts train``: per-roadblock prompts, one cached job per roadblock x method x seed."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from clap.errors import ClapError
from clap_cli.console import cli_errors, out, quiet_prefect
from clap_cli.options import CatalogOpt, EvalPartitionOpt, FindBackboneOpt, MethodsOpt, ModelDirOpt, PartitionOpt
from clap_cli.resolve import label_partition_version, method_list, planner_of, run_settings, seed_list, world_files

app = typer.Typer(help="Train per-roadblock prompts (CLAP and its baselines) and evaluate them.",
                  no_args_is_help=True)


@app.command("train")
@cli_errors
def prompts_train(world: Path = typer.Option(..., "--world", help="World folder (oracle labels, map)."),
                  catalog: str = CatalogOpt, methods: str = MethodsOpt,
                  seeds: int = typer.Option(1, "--seeds", help="Seeds 0..N-1 per trained method."),
                  protocol: str = typer.Option("test", "--protocol",
                                               help="test (train on trainval, evaluate on test) or validation (train "
                                                    "on the validation split's train role, evaluate on its held-out "
                                                    "traversal)."),
                  planner: Optional[str] = typer.Option(None, "--planner", help="Backbone hash (default: newest)."),
                  backbone: Optional[str] = FindBackboneOpt, model_dir: Optional[Path] = ModelDirOpt,
                  settings_file: Optional[Path] = typer.Option(None, "--settings", help="YAML mapping of the run's "
                                                               "settings (clap/methods/settings.py), e.g. "
                                                               "`stage2_epochs: 200`; every method's changes apply "
                                                               "on top."),
                  stage1_epochs: Optional[int] = typer.Option(None, "--stage1-epochs"),
                  stage2_epochs: Optional[int] = typer.Option(None, "--stage2-epochs"),
                  partition: str = PartitionOpt, eval_partition: Optional[str] = EvalPartitionOpt,
                  eval_views: str = typer.Option("clear", "--eval-views", help="The pixels held-out frames are "
                                                 "evaluated in, comma-separated: clear, rain/edited, dusk/edited "
                                                 "(`clap augment`), rain/world, dusk/world (`clap world "
                                                 "render-weather`). Shifted views go to frozen and the *_aug "
                                                 "pairs (Table 3).")) -> None:
    """One cached job per roadblock x method x seed: train, evaluate on held-out frames, commit both tables."""
    from clap.partition.frames import PROTOCOLS

    if protocol not in PROTOCOLS:
        raise ClapError(f"--protocol must be one of {', '.join(PROTOCOLS)}, not {protocol!r}")
    geofence, oracle = world_files(world)
    ref = planner_of(catalog, planner, backbone, model_dir)
    settings = run_settings(settings_file, stage1_epochs=stage1_epochs, stage2_epochs=stage2_epochs)
    quiet_prefect()
    from flows.train import clap_flow

    from clap.sim.world import drivable_area

    run = clap_flow(catalog, ref, oracle, geofence, method_list(methods), seed_list(seeds), settings, protocol,
                    labels=partition, eval_labels=eval_partition,
                    label_partition_version=label_partition_version(catalog, partition, eval_partition),
                    eval_views=tuple(v.strip() for v in eval_views.split(",") if v.strip()),
                    drivable_area=drivable_area(world))
    out.print(f"{len(run.job_states)} jobs ({run.trained} trained, {len(run.job_states) - run.trained} cached); "
              f"committed {', '.join(run.commit.written) or 'nothing new'}")
