"""Reading a geofence map: a GeoJSON FeatureCollection, with errors that name the file."""

from __future__ import annotations

import json
from pathlib import Path

from clap.errors import ClapError, InputFormatError


def read_features(path: str | Path) -> list:
    """The ``features`` of the FeatureCollection in ``path``."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ClapError(f"geofence file {path} does not exist") from None
    except json.JSONDecodeError as exc:
        raise InputFormatError(f"{path}: not valid JSON ({exc}); expected a GeoJSON FeatureCollection") from None
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection" or not isinstance(doc.get("features"), list):
        raise InputFormatError(f"{path}: expected a GeoJSON FeatureCollection with a 'features' list")
    return doc["features"]
