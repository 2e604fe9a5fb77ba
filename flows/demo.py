"""`clap demo`: the main job on the embedded default, as the refresh a user runs every day. The world is generated,
the refresh.yaml the template writes for it (with the demo's budgets) is run, then the demo's extras: the world's
own rain and dusk that Table 3 evaluates on, the frozen planner's diagnostics, and the labeler's partition against
the oracle's."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from prefect import flow

from clap.planner.artifacts import PlannerRef
from clap.refresh.template import TemplateOptions
from clap.sim.presets import WorldPreset
from flows.planner import diagnose_flow
from flows.refresh import RefreshRun, refresh_flow
from flows.world import world_flow
from tasks.partition import partition_report
from tasks.refresh import load_refresh_config, write_refresh_config
from tasks.world import render_world_weather


@dataclass(frozen=True, slots=True)
class DemoRun:
    world: str
    catalog: str
    config: str  # the refresh.yaml the demo wrote and ran: edit it and `clap refresh --config` it again
    refresh: RefreshRun
    diagnostics: dict  # the frozen planner as a target (clap planner diagnose)
    partition: dict  # the labeler's partition against the oracle's (clap partition report --json)

    @property
    def planner(self) -> PlannerRef:
        return self.refresh.planner


@flow(name="demo", validate_parameters=False)
def demo_flow(workdir: str, preset: WorldPreset, seed: int = 0, options: TemplateOptions = TemplateOptions(),
              show_progress: bool | None = None) -> DemoRun:
    """``options``: what the refresh.yaml written at ``workdir``/refresh.yaml says besides the defaults (methods,
    seeds, budgets, backbone, labeler, conditions); the world is generated at ``workdir``/world and the refresh
    writes ``workdir``/catalog and ``workdir``/report."""
    world = world_flow(preset, seed, str(Path(workdir) / "world"))
    if options.world_views and options.conditions:
        # the world's own rain and dusk on the frames prompts are evaluated on: a shift no editor made (Table 3)
        render_world_weather(world, options.conditions, ("test",))
    path = write_refresh_config(world, str(Path(workdir) / "refresh.yaml"), options)
    config = load_refresh_config(path)
    run = refresh_flow(config, show_progress)
    oracle, geofence = config.partition.oracle, config.map_file
    diagnostics = diagnose_flow(config.catalog, run.planner, oracle, geofence, config.planner.settings)
    quality = partition_report(config.catalog, config.labeling.labeler)
    return DemoRun(world, config.catalog, path, run, diagnostics, quality)
