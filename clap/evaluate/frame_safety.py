"""Safety sub-scores of many planned trajectories at once: each held-out frame's plan against its scene and map.

The scenes come from the catalog's annotations (clap.evaluate.scenes); a frame whose 4 s of scene is not whole (a
frame without annotations, boxes quarantined, the log ending) is left unscored rather than scored against a partial
scene, and every mean says how many frames it is over.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.dataset as pads

from clap.catalog import Catalog
from clap.evaluate.drivable import DrivableArea, read_drivable_area
from clap.evaluate.safety import Scene, score
from clap.evaluate.scenes import sample_scenes

SUB_SCORES = ("nc", "dac", "ep", "ttc", "comfort", "pdm")


@dataclass(frozen=True)
class FrameSafety:
    """Per frame: whether it was scored, whether the plan collided at fault (nc < 1), and each sub-score (NaN where
    not scored; dac and pdm also NaN without a drivable area)."""

    scored: np.ndarray  # (N,) bool
    collided: np.ndarray  # (N,) bool
    values: dict[str, np.ndarray]  # sub-score -> (N,) float

    def subset(self, mask: np.ndarray) -> dict[str, float | int | None]:
        """Means over the scored frames of ``mask``: n_scored, collision_rate and each sub-score (None where no
        frame of the mask was scored)."""
        m = mask & self.scored
        n = int(m.sum())
        out: dict[str, float | int | None] = {"n_scored": n,
                                              "collision_rate": float(self.collided[m].mean()) if n else None}
        for name in SUB_SCORES:
            v = self.values[name][m]
            v = v[np.isfinite(v)]
            out[name] = float(v.mean()) if len(v) else None
        return out


@dataclass(frozen=True)
class SafetyInputs:
    """What scoring a set of frames needs, read once: each frame's scene, its logged future and its map pose."""

    scenes: dict[str, Scene | None]
    futures: dict[str, np.ndarray]
    poses: dict[str, np.ndarray]
    area: DrivableArea | None

    @classmethod
    def load(cls, catalog: Catalog, tokens: list[str], drivable_area: str | Path | None = None) -> "SafetyInputs":
        """The scenes of ``tokens`` (sample tokens) from the catalog's frames, samples and annotations; without an
        annotations table every frame is unscored."""
        area = read_drivable_area(drivable_area) if drivable_area else None
        wanted = sorted(set(tokens))
        if catalog.version("annotations") is None or not wanted:
            return cls({t: None for t in wanted}, {}, {}, area)
        samples = catalog.read_table("samples", columns=["token", "future"],
                                     filter=pads.field("token").isin(wanted)).to_pandas()
        mine = catalog.read_table("frames", columns=["token", "log_name"],
                                  filter=pads.field("token").isin(wanted)).to_pandas()
        logs = sorted(set(mine.log_name))
        frames = catalog.read_table("frames", columns=["token", "log_name", "timestamp_us", "x", "y", "heading"],
                                    filter=pads.field("log_name").isin(logs)).to_pandas()
        annotations = catalog.read_table("annotations", filter=pads.field("log_name").isin(logs)).to_pandas()
        scenes = sample_scenes(frames, samples, annotations)
        futures = {s.token: np.asarray([list(p) for p in s.future], dtype=np.float64)
                   for s in samples.itertuples(index=False)}
        pose = frames.set_index("token")[["x", "y", "heading"]]
        poses = {t: pose.loc[t].to_numpy(dtype=np.float64) for t in wanted if t in pose.index}
        return cls({t: scenes.get(t) for t in wanted}, futures, poses, area)

    def score(self, tokens: list[str], trajectories: np.ndarray) -> FrameSafety:
        """Each frame's plan (N, 8, 3) in its ego frame against its scene (and the map, when there is one)."""
        n = len(tokens)
        scored, collided = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        values = {name: np.full(n, np.nan) for name in SUB_SCORES}
        for i, token in enumerate(tokens):
            scene = self.scenes.get(token)
            # a plan that is not finite has no footprint to check (its overlaps would all read False): unscored,
            # which n_scored shows, rather than collision-free
            if scene is None or token not in self.futures or not np.isfinite(trajectories[i]).all():
                continue
            on_drivable = None
            if self.area is not None and token in self.poses:
                on_drivable = self.area.in_ego_frame(self.poses[token])
            r = score(trajectories[i], self.futures[token], scene, on_drivable)
            scored[i], collided[i] = True, r.nc < 1.0
            for name in SUB_SCORES:
                v = getattr(r, name)
                values[name][i] = np.nan if v is None else v
        return FrameSafety(scored, collided, values)
