"""What a labeler sees of one route: its frames in time order with telemetry, the front camera's image paths and
the map context of its roadblock, read from the catalog's ``routes`` and ``frames`` tables."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pyarrow.dataset as pads

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.hashing import file_digest, stable_hash
from clap.navsim.map_context import MapContext, map_context_for


@dataclass(frozen=True, slots=True)
class RouteFrame:
    token: str
    t_s: float  # since the route's first frame
    speed: float  # m/s
    accel: float  # longitudinal, m/s^2
    heading_change_deg: float  # since the previous frame, positive to the left; 0 at the start of a run
    x: float  # global metres
    y: float
    heading: float  # global yaw, rad
    image: str  # the front camera's file, absolute


@dataclass(frozen=True, slots=True)
class RouteInput:
    route_id: str
    roadblock_id: str
    split: str
    log_name: str
    frames: tuple[RouteFrame, ...]
    map: MapContext

    @property
    def tokens(self) -> tuple[str, ...]:
        return tuple(f.token for f in self.frames)

    def fingerprint(self) -> str:
        """Changes whenever what the labeler is shown could change: the images' bytes, the telemetry, the map."""
        return stable_hash(self.route_id, self.map,
                           [(f.token, round(f.t_s, 3), round(f.speed, 4), round(f.accel, 4),
                             round(f.heading_change_deg, 4), round(f.x, 3), round(f.y, 3), round(f.heading, 5),
                             file_digest(f.image)) for f in self.frames], length=32)

    def telemetry_line(self, index: int) -> str:
        f = self.frames[index]
        return (f"Frame {index}: t = {f.t_s:.1f} s, speed {f.speed:.1f} m/s, "
                f"heading change {f.heading_change_deg:+.1f} deg")


def read_route_inputs(catalog: Catalog, splits: Sequence[str], contexts: dict[str, MapContext],
                      route_ids: set[str] | None = None) -> list[RouteInput]:
    """Every route of ``splits`` (or only ``route_ids``), in (split, route_id) order."""
    if catalog.version("routes") is None or catalog.version("frames") is None:
        raise ClapError(f"no routes in the catalog at {catalog.root}; ingest the logs first (`clap ingest`)")
    out: list[RouteInput] = []
    for split in splits:
        routes = catalog.read_table("routes", filter=pads.field("split") == split).to_pandas()
        if route_ids is not None:
            routes = routes[routes.route_id.isin(route_ids)]
        if routes.empty:
            continue
        frames = (catalog.read_table("frames", filter=pads.field("split") == split,
                                     columns=["token", "timestamp_us", "speed", "ax", "heading_change", "x", "y", "heading",
                                              "sensor_root", "cam_f0"])
                  .to_pandas().set_index("token"))
        for route in routes.sort_values("route_id").itertuples(index=False):
            tokens = list(route.tokens)
            missing = [t for t in tokens if t not in frames.index]
            if missing:
                raise ClapError(f"route {route.route_id} names frame {missing[0]} that the frames table of split "
                                f"{split!r} lacks; was the routes table written by another ingestion?")
            rows = frames.loc[tokens]
            t0 = int(rows.timestamp_us.iloc[0])
            out.append(RouteInput(
                route_id=route.route_id, roadblock_id=route.roadblock_id, split=split, log_name=route.log_name,
                frames=tuple(RouteFrame(
                    token=t, t_s=(int(r.timestamp_us) - t0) / 1e6, speed=float(r.speed), accel=float(r.ax),
                    heading_change_deg=0.0 if pd.isna(r.heading_change) else math.degrees(float(r.heading_change)),
                    x=float(r.x), y=float(r.y), heading=float(r.heading), image=str(Path(r.sensor_root) / r.cam_f0))
                    for t, r in zip(tokens, rows.itertuples(index=False))),
                map=map_context_for(contexts, route.roadblock_id)))
    return out
