"""A working ``refresh.yaml`` for a synthetic world (``clap refresh init``): every key written out, with what it
means, so the file is its own manual."""

from __future__ import annotations

import os
from pathlib import Path

from clap.errors import ClapError
from clap.refresh.config import STAGES, load

_TEMPLATE = """\
# The refresh: ingest -> planner -> label -> partition -> augment -> train -> promote -> report.
# `clap refresh --config {name}` runs it once; `clap serve --config {name}` runs it on the schedule below.
# Relative paths are read against this file's folder. Every key is checked; an unknown one is refused by name.

catalog: {catalog}          # the versioned catalog (a folder, or s3://bucket/prefix)
report: {report}            # the evaluation report's folder

sources:
  navsim_root: {world}      # NAVSIM-format logs: navsim_logs/<split>/*.pkl, sensor_blobs/<split>/<log>/
  splits: [pretrain, trainval, test]

roadblocks:
  strategy: geofence        # geofence | navsim-route | trace-cluster
  file: {geofence}          # the strategy's file (geofence: the GeoJSON of roadblock polygons)
  # map: ...                # the GeoJSON with scene words, when it is not `file`
  {drivable}

planner:
  backbone: reference       # reference (pretrained here), or qwen2_5_vl / qwen3_vl with model_dir
{planner}
labeling:
  labeler: kinematic        # kinematic (offline, free) or claude (needs ANTHROPIC_API_KEY; costs money)
  budget_usd: 5.0           # at most this much per refresh on the labeling API
  allowed_failures: 0       # routes that may fail transiently (an outage) before the refresh stops; rerun after

partition:
  train_on: oracle          # the prompts train on the world's oracle partition, or on the labeler's (kinematic)
  oracle: {oracle}

augment:
  editor: classical         # classical (CPU), qwen (a local Qwen-Image-Edit folder as model_dir, on a GPU), none
  conditions: [rain, dusk]

prompts:
  methods: [{methods}]
  seeds: {seeds}
  protocol: test            # test, or validation (a held-out trainval traversal, for choosing settings)
{prompt_settings}
promotion:                  # a new pair replaces the current one only if it beats it on held-out hard frames
  method: {promoted}
  min_gain: 0.0             # hard ADE below (1 - min_gain) x the current pair's
  normal_tolerance: 0.02    # and normal ADE at most 2% worse

schedule:
  cron: "{cron}"            # minute hour day month weekday, read by Prefect's scheduler
  timezone: UTC

until: report               # stop after this stage: {stages}
"""

QUICK_PLANNER = """\
  pretrain: {epochs: 1}     # smoke-test budgets (--quick): these check the wiring, not the method
  finetune: {epochs: 1, hint_rate: 0.0}
"""
QUICK_PROMPTS = """\
  settings: {m: 4, n: 4, stage1_epochs: 2, stage2_epochs: 2}
"""


def world_config(world: str | Path, out: str | Path, *, methods: tuple[str, ...] | None = None, seeds: int = 1,
                 quick: bool = False, cron: str = "0 3 * * *", logs: str | Path | None = None) -> str:
    """The text of a refresh config for the synthetic world at ``world``, to be written at ``out`` (paths are
    written relative to ``out``'s folder, so the pair can move together). ``logs``: read the logs from this
    NAVSIM-format folder instead of the world's own (clap.navsim.view: the logs delivered so far)."""
    world, out = Path(world).resolve(), Path(out).resolve()
    for need in ("maps/roadblocks.geojson", "oracle/labels.parquet"):
        if not (world / need).is_file():
            raise ClapError(f"{world} is not a synthetic world: it has no {need} (`clap world generate --out DIR` "
                            "writes one)")
    base = out.parent

    def rel(p: Path) -> str:
        return os.path.relpath(p, base)

    from clap.methods.registry import METHODS, PRODUCT_METHOD
    from clap.refresh.config import Prompts

    methods = tuple(methods or Prompts().methods)
    # promotion needs a trained method of the list: the product's where it is trained, else the first trained one
    trained = [m for m in methods if m in METHODS and METHODS[m].trained]
    promoted = PRODUCT_METHOD if PRODUCT_METHOD in methods or not trained else trained[0]
    text = _TEMPLATE.format(
        name=out.name, catalog="catalog", report="report", world=rel(Path(logs).resolve() if logs else world),
        geofence=rel(world / "maps" / "roadblocks.geojson"), oracle=rel(world / "oracle" / "labels.parquet"),
        methods=", ".join(methods), promoted=promoted, seeds=seeds, cron=cron, stages=", ".join(STAGES),
        planner=QUICK_PLANNER if quick else "", prompt_settings=QUICK_PROMPTS if quick else "",
        drivable=(f"drivable_area: {rel(area)}  # road surfaces the plans are checked against (safety scores)"
                  if (area := world / "maps" / "drivable_area.geojson").is_file()
                  else "# drivable_area: ...     # GeoJSON road surfaces, for drivable-area compliance"))
    return text


def write_world_config(world: str | Path, out: str | Path, **options) -> Path:
    """Write ``world_config`` at ``out`` (atomically) and check that it loads."""
    out = Path(out)
    text = world_config(world, out, **options)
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
