"""The main job on the embedded default: world -> ingestion -> frozen planner -> CLAP and every baseline
-> evaluation report."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from prefect import flow

from clap.methods.registry import DEFAULT_METHODS
from clap.methods.settings import ClapSettings
from clap.navsim.settings import IngestSettings
from clap.planner.artifacts import PlannerRef
from clap.planner.pretrain import PlannerSettings
from clap.sim.presets import WorldPreset
from clap.sim.world import SPLITS
from flows.clap import ClapRun, clap_flow
from flows.ingest import IngestRun, ingest_flow
from flows.planner import diagnose_flow, predict_flow, pretrain_flow, vlm_planner_flow
from flows.world import world_flow
from tasks.evaluate import evaluation_report


@dataclass(frozen=True, slots=True)
class DemoRun:
    world: str
    catalog: str
    ingests: dict[str, IngestRun]
    planner: PlannerRef
    diagnostics: dict  # the frozen planner as a target (clap planner diagnose)
    clap: ClapRun
    evaluation: str  # the report's Markdown file
    means: dict[str, dict[str, float]]  # method -> hard / normal / overall ADE, mean over seeds


@flow(name="demo", validate_parameters=False)
def demo_flow(workdir: str, preset: WorldPreset, seed: int = 0, settings: PlannerSettings = PlannerSettings(),
              show_progress: bool | None = None, methods: tuple[str, ...] = DEFAULT_METHODS,
              seeds: tuple[int, ...] = (0,), clap_settings: ClapSettings = ClapSettings(),
              backbone: str = "reference", model_dir: str | None = None, vlm_settings=None) -> DemoRun:
    """``backbone``: the reference planner, pretrained here; or a frozen VLM (qwen2_5_vl, qwen3_vl) read from
    ``model_dir``, with its trajectory decoder trained here (``vlm_settings``: clap.planner.qwen_planner's)."""
    world = world_flow(preset, seed, str(Path(workdir) / "world"))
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
    oracle = str(Path(world) / "oracle" / "labels.parquet")
    diagnostics = diagnose_flow(catalog, planner, oracle, geofence, settings)
    clap = clap_flow(catalog, planner, oracle, geofence, methods, seeds, clap_settings, show_progress=show_progress)
    figure_method = "clap" if "clap" in methods else methods[-1]
    evaluation = evaluation_report(catalog, str(Path(workdir) / "report"), "test", figure_method,
                                   planner.backbone_hash)
    return DemoRun(world, catalog, ingests, planner, diagnostics, clap, str(evaluation.markdown), evaluation.means)
