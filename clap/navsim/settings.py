"""Settings of the ingestion stage: one frozen record, hashed into cache keys."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from clap.errors import ClapError


# roadblock strategy -> the file it needs in ``geofence`` ("" for none); clap/navsim/roadblocks.py builds them
STRATEGY_FILES = {
    "geofence": "a geofence file (a GeoJSON FeatureCollection)",
    "navsim-route": "",
    "trace-cluster": "a model file (clap navsim fit-traces --out FILE.json) in place of the geofence",
}


@dataclass(frozen=True, slots=True)
class IngestSettings:
    split: str
    strategy: Literal["geofence", "navsim-route", "trace-cluster"] = "navsim-route"
    # the strategy's file: the GeoJSON (geofence) or the fitted model (trace-cluster, clap navsim fit-traces);
    # its content digest, not the path, enters the cache key
    geofence: str | None = None
    max_gap_s: float = 0.75  # consecutive frames further apart than this start a new run (2 Hz -> 0.5 s)
    max_route_frames: int = 14  # the paper's 6-7 s route unit at 2 Hz
    trusted_pickle: bool = False  # allow arbitrary globals in log pickles (only for files you made)

    def __post_init__(self) -> None:
        if not self.split or "/" in self.split:
            raise ClapError(f"split {self.split!r} must be a plain folder name such as 'trainval'")
        if self.strategy not in STRATEGY_FILES:
            raise ClapError(f"unknown roadblock strategy {self.strategy!r}; expected one of "
                            f"{', '.join(map(repr, STRATEGY_FILES))}")
        needs = STRATEGY_FILES[self.strategy]
        if needs and self.geofence is None:
            raise ClapError(f"the {self.strategy} strategy needs {needs}")
        if not needs and self.geofence is not None:
            raise ClapError(f"the {self.strategy} strategy takes no file; only geofence and trace-cluster take one")
        if not 0.5 < self.max_gap_s < 1.0:
            # one skipped frame leaves a 1.0 s gap, which must always split a run
            raise ClapError(f"max_gap_s {self.max_gap_s} must lie between the 0.5 s frame period and 1.0 s")
        if self.max_route_frames < 2:
            raise ClapError("max_route_frames must be at least 2")
