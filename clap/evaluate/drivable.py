"""The drivable area of a map: GeoJSON polygons in map coordinates, asked point by point.

A world writes its road surfaces to ``maps/drivable_area.geojson``; for real logs, any GeoJSON FeatureCollection of
Polygon or MultiPolygon features (a nuPlan map's lanes, intersections and car parks, exported) serves. A point is on
the area when it lies inside any polygon's outer ring and inside none of its holes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clap.errors import InputFormatError
from clap.navsim.geojson import read_features


@dataclass(frozen=True)
class DrivableArea:
    rings: tuple[tuple[np.ndarray, tuple[np.ndarray, ...]], ...]  # (outer (K, 2), holes) per polygon
    boxes: np.ndarray  # (P, 4) min x, min y, max x, max y of each outer ring

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) map coordinates -> (N,) bool."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        inside = np.zeros(len(points), dtype=bool)
        lo, hi = points.min(0), points.max(0)
        near = np.flatnonzero((self.boxes[:, 0] <= hi[0]) & (self.boxes[:, 2] >= lo[0])
                              & (self.boxes[:, 1] <= hi[1]) & (self.boxes[:, 3] >= lo[1]))
        for p in near:
            outer, holes = self.rings[p]
            here = _in_ring(points, outer)
            for hole in holes:
                here &= ~_in_ring(points, hole)
            inside |= here
        return inside

    def in_ego_frame(self, pose: np.ndarray):
        """A function of (N, 2) points in the ego frame of a frame at map pose (x, y, heading)."""
        c, s = np.cos(pose[2]), np.sin(pose[2])

        def on_drivable(points: np.ndarray) -> np.ndarray:
            points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
            world = np.stack([pose[0] + c * points[:, 0] - s * points[:, 1],
                              pose[1] + s * points[:, 0] + c * points[:, 1]], -1)
            return self.contains(world)

        return on_drivable


def _in_ring(points: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """Even-odd rule: a horizontal ray from each point crosses the ring's edges an odd number of times."""
    a, b = ring, np.roll(ring, -1, axis=0)
    px, py = points[:, 0:1], points[:, 1:2]
    straddles = (a[:, 1] > py) != (b[:, 1] > py)  # (N, K)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = a[:, 0] + (py - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return ((straddles & (px < x_at)).sum(1) % 2) == 1


def read_drivable_area(path: str | Path) -> DrivableArea:
    path = Path(path)
    rings = []
    for k, feature in enumerate(read_features(path)):
        geometry = feature.get("geometry") if isinstance(feature, dict) else None
        kind = geometry.get("type") if isinstance(geometry, dict) else None
        if kind not in ("Polygon", "MultiPolygon"):
            raise InputFormatError(f"{path}: feature {k} has geometry {kind!r}; expected a Polygon or MultiPolygon")
        polygons = [geometry.get("coordinates")] if kind == "Polygon" else geometry.get("coordinates")
        for polygon in polygons if isinstance(polygons, list) else [None]:
            try:
                parts = [np.asarray(r, dtype=np.float64)[:, :2] for r in polygon]
            except (TypeError, ValueError, IndexError):
                raise InputFormatError(f"{path}: feature {k} has coordinates that are not rings of [x, y] points") from None
            if not parts or any(len(r) < 4 or not np.isfinite(r).all() for r in parts):
                raise InputFormatError(f"{path}: feature {k} has a ring of fewer than 4 points or a number not "
                                       "finite; expected closed rings of [x, y]")
            rings.append((parts[0], tuple(parts[1:])))
    if not rings:
        raise InputFormatError(f"{path}: no polygon; expected the drivable area as Polygon features")
    boxes = np.array([[r[:, 0].min(), r[:, 1].min(), r[:, 0].max(), r[:, 1].max()] for r, _ in rings])
    return DrivableArea(tuple(rings), boxes)
