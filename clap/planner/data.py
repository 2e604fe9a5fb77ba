"""Planner inputs from the catalog: samples joined with frames, camera images decoded once.

The only way the planner sees a world is through the ingested tables and the
camera files they point to, exactly as it would see NAVSIM.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import pandas as pd
import pyarrow.dataset as pads
import torch

from clap.catalog import AUGMENTED_ROOT, Catalog  # noqa: F401  (AUGMENTED_ROOT: read from here too)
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


class NoImagesError(ClapError):
    """A view holds no image for any of the samples asked for (every edit rejected, or none made)."""


ViewSource = Literal["original", "world", "edited"]
CAMERA_COLUMNS = ("cam_f0", *SIDE_CAMERAS)  # the cameras the planner reads


@dataclass(frozen=True, slots=True)
class ImageView:
    """Which pixels of a split the planner sees: the recorded images, the world's own rain / dusk renders (written
    beside them with a ``_<condition>`` suffix), or an editor's kept edits (the ``augmented_frames`` table)."""

    condition: str = "clear"
    source: ViewSource = "original"
    augment_version: int | None = None  # the augmented_frames version an edited view reads (None: the newest)

    def __post_init__(self) -> None:
        if (self.condition == "clear") != (self.source == "original"):
            raise ValueError(f"image view {self.condition}/{self.source}: only the original images are clear")
        if self.source not in ("original", "world", "edited"):
            raise ValueError(f"unknown image source {self.source!r}; expected original, world or edited")

    @property
    def label(self) -> str:
        """``clear``, ``rain/world``, ``dusk/edited``: how tables and reports name the view."""
        return "clear" if self.source == "original" else f"{self.condition}/{self.source}"

    @classmethod
    def parse(cls, label: str) -> "ImageView":
        if label == "clear":
            return cls()
        condition, _, source = label.partition("/")
        if source not in ("world", "edited"):
            raise ClapError(f"image view {label!r}: expected clear, <condition>/world or <condition>/edited")
        return cls(condition, source)  # type: ignore[arg-type]


CLEAR = ImageView()


def suffixed(path: str, condition: str) -> str:
    """``.../CAM_F0/<stem>.jpg`` -> ``.../CAM_F0/<stem>_<condition>.jpg``: the NAVSIM-style name of a condition."""
    p = Path(path)
    return str(p.with_name(f"{p.stem}_{condition}{p.suffix}"))


def _camera_paths(catalog: Catalog, split: str, frames: pd.DataFrame, view: ImageView) -> pd.DataFrame:
    """Per token (the index), the absolute path of each planner camera's image under ``view``; tokens an edited view
    has no kept edit for are left out."""
    if view.source == "original":
        return pd.DataFrame({c: [str(Path(r) / p) for r, p in zip(frames.sensor_root, frames[c])]
                             for c in CAMERA_COLUMNS}, index=frames.index)
    if view.source == "world":
        return pd.DataFrame({c: [str(Path(r) / suffixed(p, view.condition)) for r, p in zip(frames.sensor_root,
                                                                                              frames[c])]
                             for c in CAMERA_COLUMNS}, index=frames.index)
    if catalog.version("augmented_frames") is None:
        raise ClapError(f"no augmented_frames in the catalog at {catalog.root}; run `clap augment` first")
    flt = ((pads.field("split") == split) & (pads.field("condition") == view.condition)
           & (pads.field("status") == "kept"))
    edits = catalog.read_table("augmented_frames", version=view.augment_version, filter=flt,
                               columns=["token", *CAMERA_COLUMNS]).to_pandas().set_index("token")
    base = Path(catalog.root) / AUGMENTED_ROOT
    return pd.DataFrame({c: [str(base / p) for p in edits[c]] for c in CAMERA_COLUMNS}, index=edits.index)


def _load_image(path: Path, hw: tuple[int, int]) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ClapError(f"cannot decode camera image {path}; expected a JPEG (was ingestion run on this folder?)")
    return cv2.resize(img, (hw[1], hw[0]), interpolation=cv2.INTER_AREA).transpose(2, 0, 1)


def load_split(catalog: Catalog, split: str, cameras: CameraSizes, roadblocks: set[str] | None = None,
               show_progress: bool | None = None, view: ImageView = CLEAR) -> PlannerData:
    """Every sample of ``split`` (optionally only those in ``roadblocks``), images decoded and resized, as ``view``
    shows them (an edited view holds only the samples with a kept edit)."""
    flt = pads.field("split") == split
    samples = catalog.read_table("samples", filter=flt).to_pandas()
    frames = catalog.read_table("frames", filter=flt).to_pandas().set_index("token")
    if roadblocks is not None:
        samples = samples[samples.roadblock_id.isin(roadblocks)]
    if samples.empty:
        raise ClapError(f"no samples of split {split!r} in the catalog at {catalog.root}; ingest it first")
    paths = _camera_paths(catalog, split, frames.loc[frames.index.isin(samples.token)], view)
    samples = samples[samples.token.isin(paths.index)]
    if samples.empty:
        raise NoImagesError(f"no samples of split {split!r} have {view.label} images in the catalog at "
                            f"{catalog.root}")
    label = "" if view.source == "original" else f" ({view.label})"
    return planner_data(samples, frames, paths, cameras, f"decode {split} images{label}", show_progress)


def planner_data(samples: pd.DataFrame, frames: pd.DataFrame, paths: pd.DataFrame, cameras: CameraSizes,
                 what: str = "decode images", show_progress: bool | None = None) -> PlannerData:
    """The planner's inputs of ``samples`` (rows of the ``samples`` table), with ``frames`` (the ``frames`` table
    indexed by token) and ``paths`` (per token, each camera's image file): in log and time order. A vehicle builds
    the same inputs from its own logs (clap.v2x.drive), so what it predicts is what the evaluation scored."""
    samples = samples.sort_values(["log_name", "timestamp_us"]).reset_index(drop=True)
    f = frames.loc[samples.token]
    p = paths.loc[samples.token]
    n = len(samples)
    front = np.empty((n, 3, *cameras.front_hw), np.uint8)
    side = np.empty((n, 3, 3, *cameras.side_hw), np.uint8)
    with progress(what, n, show_progress) as advance:
        for i, row in enumerate(p.itertuples(index=False)):
            front[i] = _load_image(Path(row.cam_f0), cameras.front_hw)
            for k, cam in enumerate(SIDE_CAMERAS):
                side[i, k] = _load_image(Path(getattr(row, cam)), cameras.side_hw)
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
