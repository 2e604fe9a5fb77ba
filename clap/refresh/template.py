"""A working ``refresh.yaml`` for a synthetic world (``clap refresh init``, and ``clap demo``, which runs the file it
writes): every key written out, with what it means, so the file is its own manual."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from clap.conditions import CONDITIONS
from clap.errors import ClapError
from clap.methods.settings import ClapSettings
from clap.planner.pretrain import PlannerSettings
from clap.planner.qwen_settings import QwenPlannerSettings
from clap.refresh.budgets import QUICK_PLANNER, QUICK_PROMPTS, QUICK_VLM
from clap.refresh.config import STAGES, Prompts, load

_TEMPLATE = """\
# The refresh: ingest -> planner -> label -> partition -> augment -> train -> promote -> report.
# `clap refresh --config {name}` runs it once; `clap serve --config {name}` runs it on the schedule below.
# Relative paths are read against this file's folder. Every key is checked; an unknown one is refused by name.

catalog: {catalog}          # the versioned catalog (a folder, or s3://bucket/prefix)
report: {report}            # the evaluation report's folder

sources:
  navsim_root: {world}      # NAVSIM-format logs: navsim_logs/<split>/*.pkl, sensor_blobs/<split>/<log>/
  splits: [pretrain, trainval, test]
  # inbox: ../inbox         # vehicles' uploads (`clap v2x serve --inbox`): their logs join the sources' each refresh

roadblocks:
  strategy: geofence        # geofence | navsim-route | trace-cluster
  file: {geofence}          # the strategy's file (geofence: the GeoJSON of roadblock polygons)
  # map: ...                # the GeoJSON with scene words, when it is not `file`
  {drivable}

planner:
  backbone: {backbone}{planner}
labeling:
  labeler: {labeler}        # kinematic (offline, free) or claude (needs ANTHROPIC_API_KEY; costs money)
  budget_usd: 5.0           # at most this much per refresh on the labeling API
  allowed_failures: 0       # routes that may fail transiently (an outage) before the refresh stops; rerun after

partition:
  train_on: oracle          # the prompts train on the world's oracle partition, or on the labeler's (kinematic)
  oracle: {oracle}

{augment}
prompts:
  methods: [{methods}]
  seeds: {seeds}
  protocol: test            # test, or validation (a held-out trainval traversal, for choosing settings)
{prompt_settings}
promotion:                  # a new pair replaces the current one only if it beats it on held-out hard frames
  method: {promoted}
  seed: 0
  rule:
    min_gain: 0.0           # hard ADE below (1 - min_gain) x the current pair's
    normal_tolerance: 0.02  # and normal ADE at most 2% worse

schedule:
  cron: "{cron}"            # minute hour day month weekday, read by Prefect's scheduler
  timezone: UTC

until: report               # stop after this stage: {stages}
"""

_AUGMENT = """\
augment:
  editor:
    kind: classical         # classical (CPU), or qwen (a local Qwen-Image-Edit folder as model_dir, on a GPU)
  settings:
    conditions: [{conditions}]
"""
_NO_AUGMENT = """\
augment: null               # no edits: held-out frames are evaluated clear only (and no _aug method trains)
"""


@dataclass(frozen=True, slots=True)
class TemplateOptions:
    """What a refresh.yaml for a world may choose besides the defaults: what `clap refresh init` and `clap demo`
    take as flags."""

    methods: tuple[str, ...] = Prompts().methods
    seeds: int = 1
    quick: bool = False  # the smoke-test budgets (clap/refresh/budgets.py)
    stage1_epochs: int | None = None  # the prompts' budget every method shares (None: the paper's, or quick's)
    stage2_epochs: int | None = None
    labeler: str = "kinematic"
    conditions: tuple[str, ...] = CONDITIONS  # (): no augmentation
    # also evaluate on the world's own rain and dusk (`clap world render-weather` renders them beside the test
    # images), the shift no editor made: Table 3's second column
    world_views: bool = False
    backbone: str = "reference"
    model_dir: str | None = None  # a VLM backbone's local folder
    vlm: QwenPlannerSettings | None = None  # a VLM backbone's settings (sizes, decoder epochs); None: the defaults
    cron: str = "0 3 * * *"
    logs: str | None = None  # read the logs from this NAVSIM-format folder instead of the world's own


def changes(record: Any, default: Any) -> dict:
    """The fields of ``record`` that differ from ``default``, nested records as mappings of their own changes:
    what a config file must say to make ``record`` from the defaults."""
    out = {}
    for f in dataclasses.fields(record):
        if not f.init:
            continue
        mine, theirs = getattr(record, f.name), getattr(default, f.name)
        if mine == theirs:
            continue
        if dataclasses.is_dataclass(mine) and dataclasses.is_dataclass(theirs):
            out[f.name] = changes(mine, theirs)
        elif dataclasses.is_dataclass(mine):
            out[f.name] = changes(mine, type(mine)())
        else:
            out[f.name] = list(mine) if isinstance(mine, tuple) else mine
    return out


def _flow(mapping: dict) -> str:
    return yaml.safe_dump(mapping, default_flow_style=True, sort_keys=False, width=10_000).strip()


def _planner_block(options: TemplateOptions) -> str:
    lines = []
    if options.backbone == "reference":
        lines.append("         # reference (pretrained here), or qwen2_5_vl / qwen3_vl with model_dir")
        settings = QUICK_PLANNER if options.quick else PlannerSettings()
        if settings != PlannerSettings():
            lines.append(f"  settings: {_flow(changes(settings, PlannerSettings()))}  # smoke-test budgets (--quick)")
    else:
        lines.append(f"\n  model_dir: {options.model_dir}  # the frozen VLM's local folder (nothing is downloaded)")
        vlm = options.vlm or QwenPlannerSettings()
        if options.quick:
            vlm = dataclasses.replace(vlm, epochs=QUICK_VLM.epochs)
        if vlm != QwenPlannerSettings():
            lines.append(f"  vlm: {_flow(changes(vlm, QwenPlannerSettings()))}")
    return "\n".join(lines) + "\n"


def _prompt_settings(options: TemplateOptions) -> str:
    settings = QUICK_PROMPTS if options.quick else ClapSettings()
    epochs = {k: v for k, v in (("stage1_epochs", options.stage1_epochs), ("stage2_epochs", options.stage2_epochs))
              if v is not None}
    settings = dataclasses.replace(settings, **epochs)
    lines = []
    if settings != ClapSettings():
        note = "  # smoke-test budgets (--quick)" if options.quick and not epochs else ""
        lines.append(f"  settings: {_flow(changes(settings, ClapSettings()))}{note}")
    if options.world_views and options.conditions:
        views = ["clear", *(f"{c}/{kind}" for kind in ("edited", "world") for c in options.conditions)]
        lines.append(f"  eval_views: [{', '.join(views)}]  # the editor's shifts, then the world's own (Table 3)")
    return "".join(f"{line}\n" for line in lines)


def world_config(world: str | Path, out: str | Path, options: TemplateOptions | None = None, **changes) -> str:
    """The text of a refresh config for the synthetic world at ``world``, to be written at ``out`` (paths are
    written relative to ``out``'s folder, so the pair can move together); ``changes``: fields of TemplateOptions
    (None leaves one at its default)."""
    options = dataclasses.replace(options or TemplateOptions(), **{k: v for k, v in changes.items() if v is not None})
    world, out = Path(world).resolve(), Path(out).resolve()
    for need in ("maps/roadblocks.geojson", "oracle/labels.parquet"):
        if not (world / need).is_file():
            raise ClapError(f"{world} is not a synthetic world: it has no {need} (`clap world generate --out DIR` "
                            "writes one)")
    base = out.parent

    def rel(p: Path) -> str:
        return os.path.relpath(p, base)

    from clap.methods.registry import METHODS, PRODUCT_METHOD

    methods = tuple(options.methods)
    # promotion needs a trained method of the list: the product's where it is trained, else the first trained one
    trained = [m for m in methods if m in METHODS and METHODS[m].trained]
    promoted = PRODUCT_METHOD if PRODUCT_METHOD in methods or not trained else trained[0]
    area = world / "maps" / "drivable_area.geojson"
    return _TEMPLATE.format(
        name=out.name, catalog="catalog", report="report",
        world=rel(Path(options.logs).resolve() if options.logs else world),
        geofence=rel(world / "maps" / "roadblocks.geojson"), oracle=rel(world / "oracle" / "labels.parquet"),
        methods=", ".join(methods), promoted=promoted, seeds=options.seeds, cron=options.cron,
        stages=", ".join(STAGES), backbone=options.backbone, planner=_planner_block(options),
        labeler=options.labeler, prompt_settings=_prompt_settings(options),
        augment=(_AUGMENT.format(conditions=", ".join(options.conditions)) if options.conditions else _NO_AUGMENT),
        drivable=(f"drivable_area: {rel(area)}  # road surfaces the plans are checked against (safety scores)"
                  if area.is_file() else "# drivable_area: ...     # GeoJSON road surfaces, for drivable-area compliance"))


def write_world_config(world: str | Path, out: str | Path, options: TemplateOptions | None = None,
                       **changes) -> Path:
    """Write ``world_config`` at ``out`` (atomically) and check that it loads."""
    out = Path(out)
    text = world_config(world, out, options, **changes)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(text)
    try:
        load(tmp)
    except ClapError:
        tmp.unlink()
        raise
    os.replace(tmp, out)
    return out
