"""``clap demo``: the whole pipeline on the synthetic world."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from clap.errors import ClapError
from clap_cli.console import cli_errors, out, quiet_prefect
from clap_cli.evaluate import print_means
from clap_cli.options import BackboneOpt, DemoMethodsOpt, FrontSizeOpt, ModelDirOpt, SideSizeOpt
from clap_cli.planner import print_diagnostics
from clap_cli.resolve import check_backbone, method_list, seed_list, vlm_only, vlm_settings

app = typer.Typer()


def _demo_conditions(text: str) -> tuple[str, ...]:
    """``none``, or conditions as `clap augment` takes them (checked by AugmentSettings, the one place that knows)."""
    from clap.augment.settings import CONDITIONS, AugmentSettings

    if text.strip().lower() == "none":
        return ()
    try:
        return AugmentSettings(conditions=tuple(c.strip() for c in text.split(",") if c.strip())).conditions
    except ClapError as exc:
        raise ClapError(f"--conditions {text!r}: expected some of {', '.join(CONDITIONS)} (each once), or none "
                        f"({exc})") from None


@app.command("demo")
@cli_errors
def demo(workdir: Path = typer.Option(Path("demo_data"), "--workdir", help="Writes DIR/world, DIR/catalog, DIR/report."),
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
    """The whole pipeline: world, ingestion, frozen planner, labeling and partition, augmentation, CLAP and every
    baseline, evaluation report."""
    from clap.labeling.factory import LabelerSpec
    from clap.sim.presets import preset

    chosen, seed_ids, shifts = method_list(methods), seed_list(seeds), _demo_conditions(conditions)
    from clap.methods.registry import METHODS

    for m in chosen:  # an augmentation method must not quietly train on fewer edits than its name says
        missing = [c for c in METHODS[m].changes.get("train_conditions", ()) if c not in shifts]
        if missing:
            raise ClapError(f"method {m} trains on {', '.join(missing)} edits, which --conditions "
                            f"{conditions!r} leaves out; add them, or drop {m}")
    folder = check_backbone(backbone, model_dir)
    vlm_only(folder, front_size=front_size, side_size=side_size)
    budgets = {}
    if folder is not None:
        budgets = {"backbone": backbone, "model_dir": folder,
                   "vlm_settings": vlm_settings(front_size, side_size, 1 if quick else None)}
    if quick:
        from clap.methods.settings import ClapSettings
        from clap.planner.pretrain import PlannerSettings
        from clap.planner.train import TrainSettings

        budgets.update(settings=PlannerSettings(pretrain=TrainSettings(epochs=1),
                                                finetune=TrainSettings(epochs=1, hint_rate=0.0)),
                       clap_settings=ClapSettings(m=4, n=4, stage1_epochs=2, stage2_epochs=2))
    if stage1_epochs is not None or stage2_epochs is not None:
        import dataclasses

        from clap.methods.settings import ClapSettings

        given = {k: v for k, v in (("stage1_epochs", stage1_epochs), ("stage2_epochs", stage2_epochs)) if v is not None}
        budgets["clap_settings"] = dataclasses.replace(budgets.get("clap_settings", ClapSettings()), **given)
    quiet_prefect()
    from flows.demo import demo_flow

    world = f"{preset_name!r} seed {seed}"
    # seed 0's demo world chose every preset of clap (research/journal.md): its figures are not the method's across worlds;
    # seed 0's intro world has the same main-road layouts (each roadblock's layout is drawn from the seed and its place)
    tuned = {("demo", 0): "; the world clap's presets were chosen on, so read docs/method.md for other worlds",
             ("intro", 0): "; its long-tail roadblocks and trainval traversals are those of demo seed 0, the world "
                           "clap's presets were chosen on, so read docs/method.md for other worlds"}.get((preset_name, seed), "")
    out.print(f"world: preset {world}{tuned}")
    spec = LabelerSpec(labeler)
    run = demo_flow(str(workdir.resolve()), preset(preset_name), seed, methods=chosen, seeds=seed_ids,
                    labeler=spec, conditions=shifts, **budgets)
    for split, ing in run.ingests.items():
        c = ing.commit
        out.print(f"ingested {split}: {c.n_frames:,} frames, {c.n_samples:,} samples, {c.n_routes:,} routes, "
                  f"{c.n_quarantined:,} quarantined ({ing.cached} of {c.n_logs} logs cached)")
    print_diagnostics(run.diagnostics, run.planner.backbone_hash)
    lab, plan = run.labeling, run.labeling.plan.plan
    out.print(f"labeled routes ({spec.kind}): {run.labeling.plan.n_routes:,}; sent {lab.sent:,}, skipped by triage "
              f"{len(plan.triaged):,}, cached {len(plan.cached):,}, flagged {lab.flagged:,}; ${lab.dollars:.2f}")
    overall = next((r for r in run.partition["roadblocks"] if r["roadblock_id"] == "overall"), None)
    if overall is not None:
        pct = lambda x: "-" if x is None else f"{x:.0%}"  # noqa: E731  (None: no frame to count)
        out.print(f"partition {spec.kind} against the oracle's: precision {pct(overall['precision'])}, recall "
                  f"{pct(overall['recall'])} of the challenging frames (`clap partition report` for each "
                  "roadblock; the prompts below train on the oracle's)")
    if run.augment is not None:
        a = run.augment.counts
        out.print(f"augmented (classical editor; {', '.join(shifts)}): {a.edited + a.cached:,} frame edits "
                  f"({a.cached:,} cached), {a.rejected:,} rejected by the geometry gate; {a.seconds:.0f} s")
    out.print(f"prompt jobs: {len(run.clap.job_states)} ({run.clap.trained} trained)")
    print_means(run.means, world=world)
    out.print(f"world {run.world}; catalog {run.catalog}")
    out.print(f"report: {run.evaluation}")
