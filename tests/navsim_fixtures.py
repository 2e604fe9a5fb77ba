"""Small NAVSIM-format logs that tests write themselves (tiny JPEGs)."""

from __future__ import annotations

import pickle
from collections.abc import Callable
from pathlib import Path

from clap.navsim.sample import arc_poses, drive
from clap.navsim.writer import tiny_jpeg, write_camera_files, write_log

SPLIT = "trainval"


def fixture_frames(name: str = "log-a", n: int = 16, start=(100.0, 50.0, 0.5), speed=5.0, yaw_rate=0.0,
                   roadblock_ids=("rb1",)) -> list[dict]:
    return drive(name, arc_poses(n, start, speed, yaw_rate), speed, roadblock_ids=roadblock_ids)


def write_fixture_log(root: Path, frames: list, name: str = "log-a", images: bool = True,
                      mutate: Callable[[list], object] | None = None, split: str = SPLIT) -> Path:
    """Write images for the clean frames, then corrupt the list before pickling.

    ``mutate`` changes the list in place (its return value is ignored) or
    returns a new list to pickle instead.
    """
    jpeg = tiny_jpeg()
    if images:
        for frame in frames:
            if isinstance(frame, dict):
                write_camera_files(root, split, frame, jpeg)
    payload = mutate(frames) if mutate else None
    return write_log(root, split, name, payload if isinstance(payload, list) else frames)


def write_raw(root: Path, name: str, data: bytes, split: str = SPLIT) -> Path:
    path = root / "navsim_logs" / split / f"{name}.pkl"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def pickled(obj) -> bytes:
    return pickle.dumps(obj)
