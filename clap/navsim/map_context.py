"""Map context of each roadblock, read from a geofence's feature properties: what a labeling model is told.

A geofence (clap/navsim/roadblocks.py) may carry, beside ``roadblock_id``, the properties
``intersection`` (bool), ``lane_count`` (int >= 1) and ``road_type`` (a word such as "arterial"); the synthetic
world writes all three (docs/world.md). A map that lacks one gives "unknown" for it, and a roadblock the map does not
name is unknown everywhere. A property of the wrong type is refused, never guessed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from clap.errors import InputFormatError
from clap.navsim.geojson import read_features

UNKNOWN = "unknown"


@dataclass(frozen=True, slots=True)
class MapContext:
    intersection: str  # "yes", "no" or "unknown"
    lane_count: str  # a positive integer as text, e.g. "2", or "unknown"
    road_type: str  # e.g. "arterial", or "unknown"

    def __post_init__(self) -> None:
        if self.intersection not in ("yes", "no", UNKNOWN):
            raise ValueError(f"intersection {self.intersection!r} must be 'yes', 'no' or 'unknown'")
        if self.lane_count != UNKNOWN and not (self.lane_count.isdigit() and int(self.lane_count) >= 1):
            raise ValueError(f"lane_count {self.lane_count!r} must be a positive integer or 'unknown'")
        if not self.road_type or self.road_type != self.road_type.strip():
            raise ValueError(f"road_type {self.road_type!r} must be a word or 'unknown'")


UNKNOWN_CONTEXT = MapContext(UNKNOWN, UNKNOWN, UNKNOWN)


def _context(path: Path, k: int, rb: str, props: dict) -> MapContext:
    where = f"{path}: feature {k} ({rb})"
    intersection = props.get("intersection")
    if intersection is not None and not isinstance(intersection, bool):
        raise InputFormatError(f"{where} has intersection {intersection!r}; expected true or false")
    lanes = props.get("lane_count")
    if lanes is not None and (isinstance(lanes, bool) or not isinstance(lanes, int) or lanes < 1):
        raise InputFormatError(f"{where} has lane_count {lanes!r}; expected a positive integer")
    road_type = props.get("road_type")
    if road_type is not None and (not isinstance(road_type, str) or not road_type.strip()
                                  or road_type != road_type.strip()):
        raise InputFormatError(f"{where} has road_type {road_type!r}; expected a non-empty word such as 'arterial'")
    return MapContext(
        intersection=UNKNOWN if intersection is None else ("yes" if intersection else "no"),
        lane_count=UNKNOWN if lanes is None else str(lanes),
        road_type=UNKNOWN if road_type is None else road_type,
    )


def read_map_context(geofence: str | Path | None) -> dict[str, MapContext]:
    """roadblock_id -> its map context from the geofence's feature properties; 'unknown' for any property a map lacks.

    ``None`` (no map) gives an empty mapping: every roadblock is then unknown through ``map_context_for``. Features
    sharing one roadblock_id (a roadblock drawn as several polygons) must agree on their context.
    """
    if geofence is None:
        return {}
    path = Path(geofence)
    features = read_features(path)
    contexts: dict[str, MapContext] = {}
    first: dict[str, int] = {}
    for k, feature in enumerate(features):
        if not isinstance(feature, dict):
            raise InputFormatError(f"{path}: feature {k} is a {type(feature).__name__}; expected a GeoJSON Feature")
        props = feature.get("properties") or {}
        if not isinstance(props, dict):
            raise InputFormatError(f"{path}: feature {k} has properties of type {type(props).__name__}; "
                                   "expected an object")
        rb = props.get("roadblock_id")
        if rb is None or rb == "":
            raise InputFormatError(f"{path}: feature {k} has no 'roadblock_id' property")
        rb = str(rb)  # numeric ids as the geofence strategy keys them
        context = _context(path, k, rb, props)
        if rb in contexts and contexts[rb] != context:
            raise InputFormatError(f"{path}: features {first[rb]} and {k} both have roadblock_id {rb!r} but a "
                                   f"different map context ({contexts[rb]} vs {context})")
        contexts.setdefault(rb, context)
        first.setdefault(rb, k)
    return contexts


def map_context_for(contexts: dict[str, MapContext], roadblock_id: str | None) -> MapContext:
    """The roadblock's map context; unknown everywhere when the map does not name it (or the frame has none)."""
    if roadblock_id is None:
        return UNKNOWN_CONTEXT
    return contexts.get(roadblock_id, UNKNOWN_CONTEXT)
