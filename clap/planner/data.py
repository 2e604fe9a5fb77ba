"""Planner inputs from the catalog: samples joined with frames, camera images decoded once.

The only way the planner sees a world is through the ingested tables and the
camera files they point to, exactly as it would see NAVSIM.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow.dataset as pads
import torch

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.gcpause import gc_paused
from clap.progress import progress

SIDE_CAMERAS = ("cam_l0", "cam_r0", "cam_b0")
# the scene words a map's roadblock kind is read as (the reference planner has a hint token for each)
SCENE_WORDS = ("none", "clear", "construction", "stop_sign", "blocked_lane", "crosswalk", "sharp_curve", "slow_bus")
N_HINTS = 2  # hint rows in the reference planner's suffix; id 0 ("none") fills unused ones


@dataclass(frozen=True, slots=True)
class CameraSizes:
    """The sizes a backbone's camera images are decoded at: CAM_F0, and CAM_L0 / CAM_R0 / CAM_B0."""

    front_hw: tuple[int, int]
    side_hw: tuple[int, int]

    def __post_init__(self) -> None:
        for name, (h, w) in (("front", self.front_hw), ("side", self.side_hw)):
            if h < 1 or w < 1:
                raise ValueError(f"{name} camera size {h}x{w} must be positive")


@dataclass(frozen=True)
class PlannerData:
    tokens: list[str]
    roadblock_ids: list[str | None]
    front: torch.Tensor  # (N, 3, H, W) uint8, BGR as OpenCV decodes it
    side: torch.Tensor  # (N, 3, 3, h, w) uint8: L0, R0, B0
    command: torch.Tensor  # (N,) int64
    ego: torch.Tensor  # (N, 4) vx, vy, ax, ay
    history: torch.Tensor  # (N, 4, 3)
    future: torch.Tensor  # (N, 8, 3)

    def __len__(self) -> int:
        return len(self.tokens)

    def batch(self, idx, hints: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        idx = torch.as_tensor(idx, dtype=torch.long)
        return {
            "front": self.front[idx], "side": self.side[idx], "command": self.command[idx], "ego": self.ego[idx],
            "history": self.history[idx],
            "hints": hints if hints is not None else torch.zeros(len(idx), N_HINTS, dtype=torch.long),
        }

    def subset(self, idx) -> "PlannerData":
        idx = list(idx)
        t = torch.as_tensor(idx, dtype=torch.long)
        return PlannerData([self.tokens[i] for i in idx], [self.roadblock_ids[i] for i in idx], self.front[t],
                           self.side[t], self.command[t], self.ego[t], self.history[t], self.future[t])


def _load_image(path: Path, hw: tuple[int, int]) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ClapError(f"cannot decode camera image {path}; expected a JPEG (was ingestion run on this folder?)")
    return cv2.resize(img, (hw[1], hw[0]), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)


def load_split(catalog: Catalog, split: str, cameras: CameraSizes, roadblocks: set[str] | None = None,
               show_progress: bool | None = None) -> PlannerData:
    """Every sample of ``split`` (optionally only those in ``roadblocks``), images decoded and resized."""
    flt = pads.field("split") == split
    samples = catalog.read_table("samples", filter=flt).to_pandas()
    frames = catalog.read_table("frames", filter=flt).to_pandas().set_index("token")
    if roadblocks is not None:
        samples = samples[samples.roadblock_id.isin(roadblocks)]
    if samples.empty:
        raise ClapError(f"no samples of split {split!r} in the catalog at {catalog.root}; ingest it first")
    samples = samples.sort_values(["log_name", "timestamp_us"]).reset_index(drop=True)
    f = frames.loc[samples.token]
    n = len(samples)
    front = np.empty((n, 3, *cameras.front_hw), np.uint8)
    side = np.empty((n, 3, 3, *cameras.side_hw), np.uint8)
    with progress(f"decode {split} images", n, show_progress) as advance:
        for i, (root, row) in enumerate(zip(f.sensor_root, f.itertuples())):
            base = Path(root)
            front[i] = _load_image(base / row.cam_f0, cameras.front_hw)
            for k, cam in enumerate(SIDE_CAMERAS):
                side[i, k] = _load_image(base / getattr(row, cam), cameras.side_hw)
            advance()
    with gc_paused():
        history = np.array([[list(r) for r in h] for h in samples.history], dtype=np.float32)
        future = np.array([[list(r) for r in h] for h in samples.future], dtype=np.float32)
    return PlannerData(
        tokens=samples.token.tolist(),
        roadblock_ids=[r if isinstance(r, str) else None for r in samples.roadblock_id],
        front=torch.from_numpy(front), side=torch.from_numpy(side),
        command=torch.from_numpy(f.driving_command.to_numpy().astype(np.int64)),
        ego=torch.from_numpy(f[["vx", "vy", "ax", "ay"]].to_numpy(np.float32).copy()),
        history=torch.from_numpy(history), future=torch.from_numpy(future),
    )


def scene_words(geofence: str | Path) -> dict[str, str]:
    """Roadblock id -> scene word from a geofence's ``kind`` property (a map annotation, not the oracle)."""
    doc = json.loads(Path(geofence).read_text())
    out = {}
    for feature in doc["features"]:
        props = feature.get("properties") or {}
        kind = props.get("kind")
        if kind is not None:  # ordinary roadblocks (and unknown kinds) read as "clear"
            out[str(props["roadblock_id"])] = kind if kind in SCENE_WORDS else "clear"
    return out
