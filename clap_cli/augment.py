"""``clap augment`` and ``clap augment export``: edit frames into rain and dusk, and hand the edited set on.

Flows are imported inside the commands, so ``--help`` starts without
loading Prefect.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from clap.catalog import Catalog
from clap.errors import ClapError
from clap_cli.console import cli_errors, out, quiet_prefect
from clap_cli.options import CatalogOpt


def _csv(text: str) -> tuple[str, ...]:
    return tuple(dict.fromkeys(x.strip() for x in text.split(",") if x.strip()))


app = typer.Typer()

augment_app = typer.Typer(help="Rain and dusk augmentation of the camera frames.", invoke_without_command=True)
app.add_typer(augment_app, name="augment")


@augment_app.callback()
@cli_errors
def augment(ctx: typer.Context, catalog: str = CatalogOpt,
            conditions: str = typer.Option("rain,dusk", "--conditions", help="rain, dusk or both."),
            editor: str = typer.Option("classical", "--editor", help="classical (OpenCV, the CPU default) or "
                                       "qwen (Qwen-Image-Edit through diffusers; needs --model-dir)."),
            model_dir: Optional[Path] = typer.Option(None, "--model-dir", help="A local Qwen-Image-Edit "
                                                     "diffusers folder (nothing is downloaded)."),
            lora: Optional[Path] = typer.Option(None, "--lora", help="A Lightning LoRA for fewer steps (qwen)."),
            steps: Optional[int] = typer.Option(None, "--steps", help="Denoising steps (qwen)."),
            splits: str = typer.Option("trainval,test", "--splits", help="Splits to edit."),
            device: str = typer.Option("cpu", "--device", help="cpu or cuda (qwen)."),
            roadblocks: Optional[str] = typer.Option(None, "--roadblocks", help="Comma-separated roadblock ids "
                                                     "(default: every roadblock the --labels partition holds)."),
            labels: str = typer.Option("oracle", "--labels", help="The partition source whose labels the "
                                       "edited rows inherit (and whose roadblocks are edited)."),
            seed: int = typer.Option(0, "--seed", help="Presets are drawn from this seed and each frame.")) -> None:
    """Edit every camera of every frame into each condition; cached, gated, atomic."""
    if ctx.invoked_subcommand is not None:
        return
    from clap.augment.editors import EditorSpec
    from clap.augment.settings import AugmentSettings

    if model_dir is not None and not model_dir.is_dir():
        raise ClapError(f"--model-dir {model_dir} is not a folder")
    spec = EditorSpec(editor, str(model_dir) if model_dir else None, device, steps, str(lora) if lora else None)  # type: ignore[arg-type]
    settings = AugmentSettings(conditions=_csv(conditions), seed=seed)
    chosen = _csv(roadblocks) if roadblocks else None
    quiet_prefect()
    from flows.augment import augment_flow

    run = augment_flow(catalog, spec, settings, _csv(splits), chosen, labels)
    c = run.counts
    per = f"{c.edit_seconds / c.edited * 1000:.1f} ms" if c.edited else "-"
    gate = f"{c.gate_seconds / c.edited * 1000:.1f} ms" if c.edited else "-"
    from clap.augment.store import current_rows

    rows = current_rows(Catalog(catalog), editor)
    kept, rejected = int((rows.status == "kept").sum()), int((rows.status == "rejected").sum())
    out.print(f"augmented ({editor}; {', '.join(settings.conditions)}; {', '.join(_csv(splits))}): "
              f"{c.edited + c.cached:,} frame edits, {c.edited:,} edited, {c.cached:,} cached; this run's "
              f"edits: {c.rejected:,} rejected by the gate, {c.retried:,} retried; editor {per} and gate {gate} per "
              f"4-camera timestamp, stage {c.seconds:.1f} s; augmented_frames v{run.version}"
              + ("" if run.committed else " (unchanged)")
              + f": {kept:,} kept and {rejected:,} rejected edits of the {editor} editor")


@augment_app.command("export")
@cli_errors
def export(catalog: str = CatalogOpt,
           condition: str = typer.Option(..., "--condition", help="rain or dusk."),
           split: str = typer.Option("trainval", "--split", help="The split to export."),
           out_dir: Path = typer.Option(..., "--out", help="An empty folder: navsim_logs/, sensor_blobs/ and "
                                        "the manifest are written there."),
           editor: str = typer.Option("classical", "--editor", help="Whose edits: classical or qwen.")) -> None:
    """Write a NAVSIM-layout folder in which the kept edits stand in for the original images."""
    from clap.augment.export import export_augmented
    from clap.augment.editors import EDITOR_KINDS

    if editor not in EDITOR_KINDS:
        raise ClapError(f"--editor {editor!r}: expected one of {', '.join(EDITOR_KINDS)}")
    s = export_augmented(Catalog(catalog), condition, split, out_dir, editor)
    out.print(f"exported {s.logs} logs, {s.frames:,} frames under {s.out}: {s.edited:,} edited, "
              f"{s.rejected:,} rejected (originals kept), {s.not_edited:,} not edited; manifest "
              f"{s.out / 'augmentation_manifest.json'}")
