"""The main job on the embedded default: world -> ingestion -> frozen planner -> route labeling -> partition
-> CLAP and every baseline -> evaluation report."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from prefect import flow

from clap.augment.factory import EditorSpec
from clap.augment.settings import AugmentSettings
from clap.methods.registry import DEFAULT_METHODS, PRODUCT_METHOD
from clap.methods.settings import ClapSettings
from clap.navsim.settings import IngestSettings
from clap.planner.artifacts import PlannerRef
from clap.planner.pretrain import PlannerSettings
from clap.sim.presets import WorldPreset
from clap.sim.world import SPLITS, drivable_area
from clap.labeling.factory import LabelerSpec
from flows.augment import AugmentRun, augment_flow
from flows.train import ClapRun, clap_flow
from flows.ingest import IngestRun, ingest_flow
from flows.label import LabelRun, label_flow
from flows.partition import partition_flow
from flows.planner import diagnose_flow, predict_flow, pretrain_flow, vlm_planner_flow
from flows.world import world_flow
from tasks.train import build_partition
from tasks.evaluate import evaluation_report
from tasks.world import render_world_weather
from tasks.partition import partition_report


@dataclass(frozen=True, slots=True)
class DemoRun:
    world: str
    catalog: str
    ingests: dict[str, IngestRun]
    planner: PlannerRef
    diagnostics: dict  # the frozen planner as a target (clap planner diagnose)
    labeling: LabelRun
    partition: dict  # the labeler partition against the oracle's (clap partition report --json)
    augment: AugmentRun | None  # edits of the scenario roadblocks' trainval and test frames; None: no condition
    clap: ClapRun
    evaluation: str  # the report's Markdown file
    means: dict[str, dict[str, float]]  # method -> hard / normal / overall ADE, mean over seeds


def demo_views(conditions: tuple[str, ...]) -> tuple[str, ...]:
    """The views Table 3 reads: clear, then each condition as the editor made it, then as the world rendered it."""
    return ("clear", *(f"{c}/{kind}" for kind in ("edited", "world") for c in conditions))


DEMO_VIEWS = demo_views(("rain", "dusk"))


@flow(name="demo", validate_parameters=False)
def demo_flow(workdir: str, preset: WorldPreset, seed: int = 0, settings: PlannerSettings = PlannerSettings(),
              show_progress: bool | None = None, methods: tuple[str, ...] = DEFAULT_METHODS,
              seeds: tuple[int, ...] = (0,), clap_settings: ClapSettings = ClapSettings(),
              backbone: str = "reference", model_dir: str | None = None, vlm_settings=None,
              labeler: LabelerSpec = LabelerSpec("kinematic"),
              conditions: tuple[str, ...] = ("rain", "dusk")) -> DemoRun:
    """``backbone``: the reference planner, pretrained here; or a frozen VLM (qwen2_5_vl, qwen3_vl) read from
    ``model_dir``, with its trajectory decoder trained here (``vlm_settings``: clap.planner.qwen_planner's).
    ``labeler``: the offline kinematic labeler unless a caller asks for Claude (a demo spends no money unasked);
    its partition is built and compared with the oracle's, while the prompts train on the oracle's.
    ``conditions``: the shifts of Table 3 (the world's own weather and the classical editor's); none skips both, and
    the prompts are evaluated on the clear test frames only."""
    world = world_flow(preset, seed, str(Path(workdir) / "world"))
    # the world's own rain and dusk on the frames prompts are evaluated on: a shift no editor made (Table 3)
    if conditions:
        render_world_weather(world, conditions, ("test",))
    catalog = str(Path(workdir) / "catalog")
    geofence = str(Path(world) / "maps" / "roadblocks.geojson")
    ingests = {
        split: ingest_flow(world, IngestSettings(split=split, strategy="geofence", geofence=geofence), catalog,
                           show_progress=show_progress)
        for split in SPLITS
    }
    if backbone == "reference":
        planner = pretrain_flow(catalog, geofence, settings)
    else:
        planner = vlm_planner_flow(catalog, backbone, model_dir, vlm_settings)
    predict_flow(catalog, planner, SPLITS)
    labeling = label_flow(catalog, labeler, planner.backbone_hash, ("trainval", "test"), geofence,
                          show_progress=show_progress)
    partition_flow(catalog, labeler.kind, planner.backbone_hash)
    oracle = str(Path(world) / "oracle" / "labels.parquet")
    diagnostics = diagnose_flow(catalog, planner, oracle, geofence, settings)
    # the classical editor on the roadblocks the prompts train on; clap_aug trains on the kept trainval edits and
    # Table 3 evaluates frozen and the augmentation pairs on the edited test frames too
    build_partition(catalog, oracle)
    augment = None
    if conditions:
        augment = augment_flow(catalog, EditorSpec("classical"), AugmentSettings(conditions=conditions),
                               ("trainval", "test"), None, "oracle", show_progress=show_progress)
    clap = clap_flow(catalog, planner, oracle, geofence, methods, seeds, clap_settings, show_progress=show_progress,
                     eval_views=demo_views(conditions), drivable_area=drivable_area(world))
    figure_method = PRODUCT_METHOD if PRODUCT_METHOD in methods else methods[-1]
    evaluation = evaluation_report(catalog, str(Path(workdir) / "report"), "test", figure_method,
                                   planner.backbone_hash)
    quality = partition_report(catalog, labeler.kind)
    return DemoRun(world, catalog, ingests, planner, diagnostics, labeling, quality, augment, clap,
                   str(evaluation.markdown), evaluation.means)
