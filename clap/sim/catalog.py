"""A written world's every split ingested into a catalog through the library, no Prefect: what the benchmarks and
the tests start from (the flows ingest the same way, one cached task per log)."""

from __future__ import annotations

from pathlib import Path

from clap.catalog import Catalog
from clap.navsim.staging import commit_ingest, ingest_config_hash, stage_log
from clap.navsim.discover import discover_logs
from clap.navsim.roadblocks import make_strategy
from clap.navsim.settings import IngestSettings
from clap.sim.world import SPLITS


def ingest_world(world: str | Path, catalog: Catalog, code: str = "library") -> Catalog:
    """Ingest ``world``'s splits with its geofence as the roadblock strategy; returns the catalog."""
    world = Path(world)
    geofence = str(world / "maps" / "roadblocks.geojson")
    for split in SPLITS:
        settings = IngestSettings(split=split, strategy="geofence", geofence=geofence)
        strategy = make_strategy("geofence", geofence)
        staged = [stage_log(catalog, ref, settings, strategy) for ref in discover_logs(world, split)]
        commit_ingest(catalog, staged, settings, ingest_config_hash(settings, strategy), code, str(world))
    return catalog
