"""``clap demo``: the whole pipeline on the synthetic world, as a refresh: the world, its refresh.yaml (written
beside it with the demo's budgets), the refresh, and the demo's extras."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from clap.errors import ClapError
from clap_cli.console import cli_errors, out, quiet_prefect
from clap_cli.evaluate import print_means
from clap_cli.options import BackboneOpt, DemoMethodsOpt, FrontSizeOpt, ModelDirOpt, SideSizeOpt
from clap_cli.planner import print_diagnostics
from clap_cli.refresh import print_stages
from clap_cli.resolve import check_backbone, condition_list, method_list, vlm_only, vlm_settings

app = typer.Typer()

# seed 0's demo world chose every preset of clap (research/journal.md): its figures are not the method's across
# worlds; seed 0's intro world has the same main-road layouts (each roadblock's layout is drawn from the seed and its
# place)
TUNED = {("demo", 0): "; the world clap's presets were chosen on, so read docs/method.md for other worlds",
         ("intro", 0): "; its long-tail roadblocks and trainval traversals are those of demo seed 0, the world "
                       "clap's presets were chosen on, so read docs/method.md for other worlds"}


@app.command("demo")
@cli_errors
def demo(workdir: Path = typer.Option(Path("demo_data"), "--workdir", help="Writes DIR/world, DIR/refresh.yaml, "
                                      "DIR/catalog, DIR/report."),
         seed: int = typer.Option(0, "--seed", help="World seed."),
         preset_name: str = typer.Option("demo", "--preset", help="World preset (tiny is for quick checks)."),
         methods: str = DemoMethodsOpt,
         seeds: int = typer.Option(1, "--seeds", help="Prompt-training seeds per method."),
         stage1_epochs: Optional[int] = typer.Option(None, "--stage1-epochs", help="Stage-1 epochs of the "
                                                     "budget every method shares (default the paper's 50; `make demo` "
                                                     "runs 20)."),
         stage2_epochs: Optional[int] = typer.Option(None, "--stage2-epochs", help="Stage-2 epochs (default "
                                                     "the paper's 100; `make demo` runs 40)."),
         quick: bool = typer.Option(False, "--quick", help="Smoke-test budgets (1 pretraining epoch, 2 + 2 prompt "
                                                          "epochs of 4 + 4 rows): checks the wiring, not the method."),
         backbone: str = BackboneOpt, model_dir: Optional[Path] = ModelDirOpt,
         front_size: Optional[str] = FrontSizeOpt, side_size: Optional[str] = SideSizeOpt,
         labeler: str = typer.Option("kinematic", "--labeler", help="Route labeler: kinematic (offline), or "
                                     "claude (needs ANTHROPIC_API_KEY; the demo never spends money unasked)."),
         conditions: str = typer.Option("rain,dusk", "--conditions", help="Shifts for Table 3: the world's own "
                                        "weather and the classical editor's (comma-separated; none: neither, and "
                                        "the prompts are evaluated on clear frames only).")) -> None:
    """The whole pipeline as one refresh: world, ingestion, frozen planner, labeling and partition, augmentation,
    CLAP and every baseline, promotion, evaluation report. The refresh.yaml it runs stays in --workdir: edit it and
    `clap refresh --config DIR/refresh.yaml` runs it again."""
    from clap.labeling.labelers import LabelerSpec
    from clap.methods.registry import missing_edits
    from clap.refresh.template import TemplateOptions
    from clap.sim.presets import preset

    if seeds < 1:
        raise ClapError("--seeds must be at least 1")
    chosen, shifts = method_list(methods), condition_list(conditions, allow_none=True)
    for m, missing in missing_edits(chosen, shifts).items():  # refused before any work, as the config would
        raise ClapError(f"method {m} trains on {', '.join(missing)} edits, which --conditions {conditions!r} leaves "
                        f"out; add them, or drop {m}")
    spec = LabelerSpec(labeler)
    folder = check_backbone(backbone, model_dir)
    vlm_only(folder, front_size=front_size, side_size=side_size)
    options = TemplateOptions(methods=chosen, seeds=seeds, quick=quick, stage1_epochs=stage1_epochs,
                              stage2_epochs=stage2_epochs, labeler=spec.kind, conditions=shifts, world_views=True,
                              backbone=backbone, model_dir=folder,
                              vlm=None if folder is None else vlm_settings(front_size, side_size))
    quiet_prefect()
    from flows.demo import demo_flow

    world = f"{preset_name!r} seed {seed}"
    out.print(f"world: preset {world}{TUNED.get((preset_name, seed), '')}")
    run = demo_flow(str(workdir.resolve()), preset(preset_name), seed, options)
    refresh = run.refresh
    out.print(f"refresh config: {run.config} (this demo is that refresh: edit it, then `clap refresh --config "
              f"{run.config}` runs it again)", highlight=False, soft_wrap=True)
    print_stages(out, refresh.stages)
    for settings, ing in zip(refresh.ingest_settings, refresh.ingests):
        c = ing.commit
        out.print(f"ingested {settings.split}: {c.n_frames:,} frames, {c.n_samples:,} samples, {c.n_routes:,} routes, "
                  f"{c.n_quarantined:,} quarantined ({ing.cached} of {c.n_logs} logs cached)")
    print_diagnostics(run.diagnostics, run.planner.backbone_hash)
    lab, plan = refresh.labeling, refresh.labeling.plan.plan
    out.print(f"labeled routes ({spec.kind}): {lab.plan.n_routes:,}; sent {lab.sent:,}, skipped by triage "
              f"{len(plan.triaged):,}, cached {len(plan.cached):,}, flagged {lab.flagged:,}; ${lab.dollars:.2f}")
    overall = next((r for r in run.partition["roadblocks"] if r["roadblock_id"] == "overall"), None)
    if overall is not None:
        pct = lambda x: "-" if x is None else f"{x:.0%}"  # noqa: E731  (None: no frame to count)
        out.print(f"partition {spec.kind} against the oracle's: precision {pct(overall['precision'])}, recall "
                  f"{pct(overall['recall'])} of the challenging frames (`clap partition report` for each "
                  "roadblock; the prompts below train on the oracle's)")
    if refresh.augment is not None:
        a = refresh.augment.counts
        out.print(f"augmented (classical editor; {', '.join(shifts)}): {a.edited + a.cached:,} frame edits "
                  f"({a.cached:,} cached), {a.rejected:,} rejected by the geometry gate; {a.seconds:.0f} s")
    out.print(f"prompt jobs: {len(refresh.train.job_states)} ({refresh.train.trained} trained)")
    print_means(refresh.means, world=world)
    if refresh.promoted:
        out.print(f"promoted: {', '.join(refresh.promoted)}")
    out.print(f"world {run.world}; catalog {run.catalog}")
    out.print(f"report: {refresh.report}")
