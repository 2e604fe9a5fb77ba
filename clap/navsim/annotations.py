"""A frame's ``anns`` (the annotated boxes a NAVSIM log carries) read and checked, box by box.

NAVSIM's layout: ``gt_boxes`` (N, 7) x, y, z, length, width, height, yaw in the ego frame; ``gt_names`` (N,) one
of NAVSIM's classes; ``gt_velocity_3d`` (N, 3) the object's velocity turned into the ego frame; ``instance_tokens``
one per box, ``track_tokens`` one per object for its whole life in the log. The private test split carries no
``anns``: such a frame has no scene (``None``), which is not the same as an empty one.

A box with an unusable number, class or token is dropped and named in the quarantine; the frame keeps the rest and
counts what it lost (``dropped``), so a check against the scene can refuse a frame it cannot see whole. An ``anns``
whose parts do not fit together (not a dict, lengths that disagree) leaves the frame without a scene.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

NAVSIM_CLASSES = frozenset({"vehicle", "pedestrian", "bicycle", "traffic_cone", "barrier", "czone_sign", "generic_object"})
ANN_KEYS = ("gt_boxes", "gt_names", "gt_velocity_3d", "instance_tokens", "track_tokens")
# far past a lidar's reach and any road object: what is beyond is a broken box, not a far one
MAX_BOX_DISTANCE_M = 1000.0
MAX_BOX_SIZE_M = 50.0  # a road train is 53 m; no annotated class comes near
MAX_OBJECT_SPEED = 100.0  # m/s
MAX_BOXES = 4096  # per frame; a crowded nuPlan frame has a few hundred


@dataclass(frozen=True, slots=True)
class FrameScene:
    """The usable boxes of one frame, each array of length N, and how many of the frame's boxes were dropped."""

    boxes: np.ndarray  # (N, 7) float64
    velocities: np.ndarray  # (N, 3) float64
    names: list[str]
    instance_tokens: list[str]
    track_tokens: list[str]
    dropped: int = 0

    def __len__(self) -> int:
        return len(self.names)


def read_scene(anns: Any, usable_token, show) -> tuple[FrameScene | None, list[str], str | None]:
    """``anns`` of one frame -> (its scene or None, one problem per dropped box, why the whole ``anns`` is unusable).

    ``usable_token`` and ``show`` are the reader's own checks and quoting, so a reason reads like every other."""
    if anns is None:
        return None, [], None
    if not isinstance(anns, dict):
        return None, [], f"anns is a {type(anns).__name__}; expected a dict of {', '.join(ANN_KEYS)}"
    missing = [k for k in ANN_KEYS if k not in anns]
    if missing:
        return None, [], f"anns lacks {missing}; expected every one of {', '.join(ANN_KEYS)}"
    try:
        boxes = _numbers(anns["gt_boxes"], 7)
        velocities = _numbers(anns["gt_velocity_3d"], 3)
    except ValueError as exc:
        return None, [], f"anns.{exc}"
    n = len(boxes)
    if n > MAX_BOXES:
        return None, [], f"anns has {n} boxes; expected at most {MAX_BOXES} in a frame"
    names, instance, track = anns["gt_names"], anns["instance_tokens"], anns["track_tokens"]
    for key, value in (("gt_names", names), ("instance_tokens", instance), ("track_tokens", track)):
        if not isinstance(value, (list, tuple, np.ndarray)) or np.ndim(value) != 1:
            return None, [], f"anns.{key} is {show(value)}; expected a list of {n} (one per box)"
    lengths = {"gt_boxes": n, "gt_velocity_3d": len(velocities), "gt_names": len(names),
               "instance_tokens": len(instance), "track_tokens": len(track)}
    if len(set(lengths.values())) > 1:
        return None, [], f"anns lengths disagree ({', '.join(f'{k} {v}' for k, v in lengths.items())}); expected one per box"

    with np.errstate(invalid="ignore", over="ignore"):
        finite = np.isfinite(boxes).all(1) & np.isfinite(velocities).all(1)
        far = (np.abs(boxes[:, :3]) > MAX_BOX_DISTANCE_M).any(1)
        size_ok = ((boxes[:, 3:6] > 0) & (boxes[:, 3:6] <= MAX_BOX_SIZE_M)).all(1)
        fast = np.linalg.norm(np.where(np.isfinite(velocities), velocities, 0.0), axis=1) > MAX_OBJECT_SPEED
    keep, problems, seen_tracks = [], [], {}
    for k in range(n):
        name, inst, trk = names[k], instance[k], track[k]
        name = str(name) if isinstance(name, (str, np.str_)) else name
        where = f"box {k}"
        if not finite[k]:
            problems.append(f"{where}: {boxes[k].tolist()} / velocity {velocities[k].tolist()} is not finite; expected numbers")
        elif far[k]:
            problems.append(f"{where}: centre {boxes[k, :3].tolist()} lies beyond {MAX_BOX_DISTANCE_M:g} m of the ego; "
                            "expected x, y, z in the ego frame, metres")
        elif not size_ok[k]:
            problems.append(f"{where}: size {boxes[k, 3:6].tolist()} is not within (0, {MAX_BOX_SIZE_M:g}] m; "
                            "expected length, width, height")
        elif fast[k]:
            problems.append(f"{where}: velocity {velocities[k].tolist()} exceeds {MAX_OBJECT_SPEED:g} m/s")
        elif not isinstance(name, str) or name not in NAVSIM_CLASSES:
            problems.append(f"{where}: class {show(name)} is not one of NAVSIM's ({', '.join(sorted(NAVSIM_CLASSES))})")
        elif not usable_token(inst):
            problems.append(f"{where}: instance token {show(inst)} is not a usable token")
        elif not usable_token(trk):
            problems.append(f"{where}: track token {show(trk)} is not a usable token")
        elif trk in seen_tracks:
            problems.append(f"{where}: track token {trk} is box {seen_tracks[trk]}'s too; expected one box per object")
        else:
            seen_tracks[trk] = k
            keep.append(k)
            continue
    idx = np.array(keep, dtype=np.int64)
    boxes = boxes[idx].copy()
    boxes[:, 6] = np.arctan2(np.sin(boxes[:, 6]), np.cos(boxes[:, 6]))  # any turn count reads as one yaw
    scene = FrameScene(boxes=boxes, velocities=velocities[idx].copy(), names=[str(names[k]) for k in keep],
                       instance_tokens=[str(instance[k]) for k in keep], track_tokens=[str(track[k]) for k in keep],
                       dropped=n - len(keep))
    return scene, problems, None


def _numbers(value: Any, width: int) -> np.ndarray:
    """An (N, width) float64 array of ``value`` or ValueError naming the key's problem."""
    key = "gt_boxes" if width == 7 else "gt_velocity_3d"
    try:
        got = np.shape(value)
        arr = np.asarray(value)
    except Exception:  # ragged lists, integers past int64, ...
        raise ValueError(f"{key} is not an array; expected (N, {width}) numbers") from None
    if got == (0,):  # an empty frame written as a flat empty list
        return np.zeros((0, width))
    if len(got) != 2 or got[1] != width:
        raise ValueError(f"{key} has shape {got}; expected (N, {width})")
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"{key} holds non-numeric values; expected (N, {width}) numbers")
    with np.errstate(over="ignore", invalid="ignore"):
        return arr.astype(np.float64)
