"""Roadblock assignment strategies: which roadblock each frame is in.

- ``geofence``: a GeoJSON FeatureCollection of (Multi)Polygons with a
  ``roadblock_id`` property; a frame belongs to the polygon that covers its
  global (x, y). Where polygons overlap, the smallest one wins: a geofence drawn
  around one obstacle inside a larger road region is the more specific key.
- ``navsim-route``: no map; the nuPlan scene's ``roadblock_ids`` route is the
  key (ids joined by ``|``), empty routes get none.
- ``trace-cluster``: no map; the nearest road piece of a model fitted on GPS
  traces by position and heading (clap/navsim/trace_cluster.py,
  ``clap navsim fit-traces``). It is the only strategy that reads the heading.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import shapely
from shapely.geometry import shape
from shapely.strtree import STRtree

from clap.errors import ClapError, InputFormatError
from clap.hashing import file_digest
from clap.navsim.geojson import read_features
from clap.navsim.settings import STRATEGY_FILES
from clap.navsim.trace_cluster import TraceClusterStrategy

STRATEGIES = tuple(STRATEGY_FILES)  # geofence, navsim-route, trace-cluster


class RoadblockStrategy(Protocol):
    name: str

    def assign(self, xy: np.ndarray, route_ids: list[list[str]], *,
               heading: np.ndarray | None = None) -> list[str | None]:
        """Roadblock key per frame; xy: (N, 2) global metres; route_ids: each frame's scene route; heading: (N,)
        radians, global frame (only trace-cluster needs it, and refuses to assign without it)."""
        ...

    def fingerprint(self) -> str:
        """Changes whenever the assignment could change (for cache keys)."""
        ...


@dataclass(frozen=True)
class NavsimRouteStrategy:
    name: str = "navsim-route"

    def assign(self, xy: np.ndarray, route_ids: list[list[str]], *,
               heading: np.ndarray | None = None) -> list[str | None]:
        return ["|".join(r) if r else None for r in route_ids]

    def fingerprint(self) -> str:
        return self.name


class GeofenceStrategy:
    name = "geofence"

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        features = read_features(self.path)
        ids, polygons = [], []
        for k, feature in enumerate(features):
            props = (feature or {}).get("properties") or {}
            rb = props.get("roadblock_id")
            if rb is None or rb == "":
                raise InputFormatError(f"{self.path}: feature {k} has no 'roadblock_id' property")
            try:
                geom = shape(feature["geometry"])
            except Exception as exc:
                raise InputFormatError(f"{self.path}: feature {k} ({rb}) has an unreadable geometry: {exc}") from None
            if geom.geom_type not in ("Polygon", "MultiPolygon") or geom.is_empty:
                raise InputFormatError(f"{self.path}: feature {k} ({rb}) is a {geom.geom_type}; expected a Polygon or MultiPolygon")
            if not geom.is_valid:
                raise InputFormatError(f"{self.path}: feature {k} ({rb}) is not a valid polygon ({shapely.is_valid_reason(geom)})")
            ids.append(str(rb))
            polygons.append(geom)
        if not polygons:
            raise InputFormatError(f"{self.path}: the FeatureCollection has no features")
        self.roadblock_ids = ids
        self._areas = np.array([p.area for p in polygons])
        self._tree = STRtree(polygons)
        self._digest = file_digest(self.path)

    def assign(self, xy: np.ndarray, route_ids: list[list[str]], *,
               heading: np.ndarray | None = None) -> list[str | None]:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        out: list[str | None] = [None] * len(xy)
        if len(xy) == 0:
            return out
        points = shapely.points(xy)
        point_idx, poly_idx = self._tree.query(points, predicate="intersects")
        best_area = np.full(len(xy), np.inf)
        for p, g in zip(point_idx.tolist(), poly_idx.tolist()):
            if self._areas[g] < best_area[p]:
                best_area[p] = self._areas[g]
                out[p] = self.roadblock_ids[g]
        return out

    def fingerprint(self) -> str:
        return f"{self.name}:{self._digest}"


def make_strategy(name: str, geofence: str | Path | None = None) -> RoadblockStrategy:
    """The named strategy; ``geofence`` is its file: the GeoJSON for geofence, the fitted model for trace-cluster."""
    if name == "geofence":
        if geofence is None:
            raise ClapError("the geofence strategy needs a GeoJSON file (--roadblocks FILE)")
        return GeofenceStrategy(geofence)
    if name == "navsim-route":
        if geofence is not None:
            raise ClapError("the navsim-route strategy takes no geofence file; drop --roadblocks or use --strategy geofence")
        return NavsimRouteStrategy()
    if name == "trace-cluster":
        if geofence is None:
            raise ClapError("the trace-cluster strategy needs a model file (write one with "
                            "clap navsim fit-traces --out FILE.json) in place of the geofence")
        return TraceClusterStrategy(geofence)
    raise ClapError(f"unknown roadblock strategy {name!r}; expected one of {', '.join(map(repr, STRATEGIES))}")
