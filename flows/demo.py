"""The main job on the embedded default: world -> ingestion -> frozen planner -> report."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from prefect import flow

from clap.navsim.settings import IngestSettings
from clap.planner.artifacts import PlannerRef
from clap.planner.pipeline import PlannerSettings
from clap.sim.presets import WorldPreset
from clap.sim.world import SPLITS
from flows.ingest import IngestRun, ingest_flow
from flows.planner import predict_flow, pretrain_flow, report_flow
from flows.world import world_flow


@dataclass(frozen=True, slots=True)
class DemoRun:
    world: str
    catalog: str
    ingests: dict[str, IngestRun]
    planner: PlannerRef
    report: dict


@flow(name="demo", validate_parameters=False)
def demo_flow(workdir: str, preset: WorldPreset, seed: int = 0, settings: PlannerSettings = PlannerSettings(),
              show_progress: bool | None = None) -> DemoRun:
    world = world_flow(preset, seed, str(Path(workdir) / "world"))
    catalog = str(Path(workdir) / "catalog")
    geofence = str(Path(world) / "maps" / "roadblocks.geojson")
    ingests = {
        split: ingest_flow(world, IngestSettings(split=split, strategy="geofence", geofence=geofence), catalog,
                           show_progress=show_progress)
        for split in SPLITS
    }
    planner = pretrain_flow(catalog, geofence, settings)
    predict_flow(catalog, planner, SPLITS)
    report = report_flow(catalog, planner, str(Path(world) / "oracle" / "labels.parquet"), geofence, settings)
    return DemoRun(world, catalog, ingests, planner, report)
