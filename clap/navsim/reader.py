"""Read one NAVSIM log pickle into validated, columnar frame metadata.

Metadata only: camera files are checked for existence through one directory
listing per camera folder, never opened. Every problem becomes a
``QuarantineEntry`` that names the file, the frame and what was expected; the
frames that pass go on. Format: docs/ingestion.md (NAVSIM v1.1 flat list of
frame dicts; the older OpenScene v1.0 dict of scenes is read by flattening).
"""

from __future__ import annotations

import io
import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clap.errors import InputFormatError
from clap.gcpause import gc_paused
from clap.navsim import CAMERAS

CAMERA_SET = frozenset(CAMERAS)
REQUIRED_KEYS = frozenset(
    {
        "token",
        "frame_idx",
        "timestamp",
        "log_name",
        "scene_token",
        "map_location",
        "roadblock_ids",
        "ego2global_translation",
        "ego2global_rotation",
        "ego_dynamic_state",
        "driving_command",
        "cams",
    }
)

# A log pickle holds plain containers, numpy arrays and numpy scalars. Loading
# anything else would run code named by the file, so the default loader refuses it.
_ALLOWED_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("collections", "OrderedDict"),
}


class _NumpyOnlyUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED_GLOBALS:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(
            f"global {module}.{name} is not allowed (a NAVSIM log holds only containers and numpy arrays)"
        )


@dataclass(frozen=True, slots=True)
class QuarantineEntry:
    source: str  # path relative to the NAVSIM root
    action: str  # dropped_file | dropped_frame | kept_pose_only
    reason: str
    log_name: str | None = None
    frame_index: int | None = None  # position in the pickle's frame list
    token: str | None = None


@dataclass(frozen=True, slots=True)
class LogFrames:
    """The usable frames of one log in time order; every array has length N."""

    source: str
    log_name: str
    split: str
    format_version: str  # "v1.1" or "v1.0"
    frame_index: np.ndarray  # (N,) int64, position in the pickle
    tokens: list[str]
    scene_tokens: list[str]
    frame_idx: np.ndarray  # (N,) int64
    timestamp_us: np.ndarray  # (N,) int64
    map_location: list[str]
    roadblock_ids: list[list[str]]
    translation: np.ndarray  # (N, 3) global x, y, z; metres
    rotation: np.ndarray  # (N, 4) w, x, y, z
    dynamic: np.ndarray  # (N, 4) vx, vy, ax, ay; ego frame
    command: np.ndarray  # (N,) int32: 0 left, 1 straight, 2 right, 3 unknown
    cam_paths: dict[str, list[str]]  # camera -> data_path per frame, relative to sensor_blobs/<split>
    lidar_paths: list[str | None]
    missing_cameras: list[list[str]]

    def __post_init__(self) -> None:
        n = len(self.tokens)
        for name in ("frame_index", "frame_idx", "timestamp_us", "command"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"{name} must have shape ({n},)")
        for name, width in (("translation", 3), ("rotation", 4), ("dynamic", 4)):
            if getattr(self, name).shape != (n, width):
                raise ValueError(f"{name} must have shape ({n}, {width})")

    def __len__(self) -> int:
        return len(self.tokens)


@dataclass(frozen=True, slots=True)
class LogReadResult:
    frames: LogFrames | None  # None when the file itself is unusable
    quarantine: list[QuarantineEntry] = field(default_factory=list)
    n_raw_frames: int = 0


class SensorIndex:
    """Existence checks for camera files by one directory listing per folder."""

    def __init__(self, sensor_root: Path) -> None:
        self.sensor_root = sensor_root
        self._folders: set[str] = set()
        self._files: set[str] = set()  # data paths, relative to sensor_root

    def exists(self, data_path: str) -> bool:
        if data_path in self._files:
            return True
        folder = data_path.rpartition("/")[0]
        if folder in self._folders:
            return False
        self._folders.add(folder)
        try:
            with os.scandir(self.sensor_root / folder) as entries:
                self._files.update(f"{folder}/{e.name}" for e in entries if e.is_file())
        except (FileNotFoundError, NotADirectoryError):
            pass
        return data_path in self._files


def load_log_pickle(path: Path, *, trusted: bool = False) -> Any:
    """Unpickle a log file; ``InputFormatError`` names the file and the cause."""
    data = path.read_bytes()  # OSError propagates: the caller retries I/O, not bad bytes
    try:
        if trusted:
            return pickle.loads(data)
        return _NumpyOnlyUnpickler(io.BytesIO(data)).load()
    except Exception as exc:  # corrupt or truncated files raise many types
        raise InputFormatError(
            f"cannot unpickle ({type(exc).__name__}: {exc}); expected a NAVSIM log pickle (list of frame dicts)"
        ) from None


def _as_frame_list(raw: Any) -> tuple[list[Any], str]:
    if isinstance(raw, list):
        return raw, "v1.1"
    if isinstance(raw, dict) and raw and all(isinstance(v, list) for v in raw.values()):
        # OpenScene v1.0: scene_token -> frames. Flatten to one time-ordered log;
        # frames shared by two scenes appear once.
        frames, seen = [], set()
        for scene in raw.values():
            for frame in scene:
                token = frame.get("token") if isinstance(frame, dict) else None
                if isinstance(token, str):
                    if token in seen:
                        continue
                    seen.add(token)
                frames.append(frame)  # frames without a usable token go on, to be quarantined
        frames.sort(key=_time_key)  # stable: frames without an integer timestamp keep their place at the end
        return frames, "v1.0"
    raise InputFormatError(
        f"top level is a {type(raw).__name__}; expected a list of frame dicts (NAVSIM v1.1) "
        "or a dict of scene_token -> list of frames (OpenScene v1.0)"
    )


def read_log(path: Path, navsim_root: Path, split: str, *, trusted_pickle: bool = False) -> LogReadResult:
    """Parse and validate one log pickle; never raises for bad content, only for I/O errors."""
    with gc_paused():
        return _read_log(path, navsim_root, split, trusted_pickle)


def _read_log(path: Path, navsim_root: Path, split: str, trusted_pickle: bool) -> LogReadResult:
    source = _relative(path, navsim_root)
    log_name = path.stem
    try:
        raw, version = _as_frame_list(load_log_pickle(path, trusted=trusted_pickle))
    except InputFormatError as exc:
        return LogReadResult(None, [QuarantineEntry(source, "dropped_file", f"{source}: {exc}", log_name)])

    quarantine: list[QuarantineEntry] = []

    def reject(i: int, frame: Any, problem: str, action: str = "dropped_frame") -> None:
        token = frame.get("token") if isinstance(frame, dict) and isinstance(frame.get("token"), str) else None
        where = f"{source} frame {i}" + (f" (token {token})" if token else "")
        quarantine.append(QuarantineEntry(source, action, f"{where}: {problem}", log_name, i, token))

    # 1. structure, per frame
    candidates: list[tuple[int, dict]] = []
    for i, frame in enumerate(raw):
        problem = _structure_problem(frame)
        if problem:
            reject(i, frame, problem)
        else:
            candidates.append((i, frame))

    # 2. numbers, vectorised over the structurally sound frames
    if candidates:
        trans = np.array([f["ego2global_translation"] for _, f in candidates], dtype=np.float64).reshape(-1, 3)
        rot = np.array([f["ego2global_rotation"] for _, f in candidates], dtype=np.float64).reshape(-1, 4)
        dyn = np.array([f["ego_dynamic_state"] for _, f in candidates], dtype=np.float64).reshape(-1, 4)
        cmd = np.array([f["driving_command"] for _, f in candidates], dtype=np.float64).reshape(-1, 4)
        bad_pose = ~np.isfinite(trans).all(1) | ~np.isfinite(rot).all(1)
        bad_rot = np.linalg.norm(np.where(np.isfinite(rot), rot, 1.0), axis=1) < 1e-6
        bad_dyn = ~np.isfinite(dyn).all(1)
        one_hot = (np.isin(cmd, (0.0, 1.0)).all(1)) & (cmd.sum(1) == 1.0)
        keep = np.ones(len(candidates), dtype=bool)
        for k, (i, frame) in enumerate(candidates):
            if bad_pose[k]:
                reject(i, frame, f"pose is not finite (translation {trans[k].tolist()}, rotation {rot[k].tolist()}); expected finite numbers")
            elif bad_rot[k]:
                reject(i, frame, f"ego2global_rotation {rot[k].tolist()} has zero norm; expected a unit (w, x, y, z) quaternion")
            elif bad_dyn[k]:
                reject(i, frame, f"ego_dynamic_state {dyn[k].tolist()} is not finite; expected [vx, vy, ax, ay]")
            elif not one_hot[k]:
                reject(i, frame, f"driving_command {cmd[k].tolist()} is not one-hot; expected (left, straight, right, unknown)")
            else:
                continue
            keep[k] = False
    else:
        trans, rot, dyn, cmd, keep = (np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 4)), np.zeros((0, 4)), np.zeros(0, bool))

    # 3. order and uniqueness, in file order
    order_keep = np.zeros(len(candidates), dtype=bool)
    seen_tokens: dict[str, int] = {}
    last_ts, last_i = None, None
    for k, (i, frame) in enumerate(candidates):
        if not keep[k]:
            continue
        token, ts = frame["token"], int(frame["timestamp"])
        if token in seen_tokens:
            reject(i, frame, f"duplicate token, first seen at frame {seen_tokens[token]}; expected unique frame tokens")
            continue
        if last_ts is not None and ts <= last_ts:
            kind = "duplicates" if ts == last_ts else "is before"
            reject(i, frame, f"timestamp {ts} {kind} the previous frame's {last_ts} (frame {last_i}); expected strictly increasing timestamps")
            continue
        seen_tokens[token] = i
        last_ts, last_i = ts, i
        order_keep[k] = True

    kept = [candidates[k] for k in np.flatnonzero(order_keep)]
    # 4. camera files: missing images keep the pose (neighbours need it) but the frame is no sample
    sensors = SensorIndex(navsim_root / "sensor_blobs" / split)
    cam_paths: dict[str, list[str]] = {cam: [] for cam in CAMERAS}
    missing_cameras: list[list[str]] = []
    for i, frame in kept:
        cams = frame["cams"]
        missing = []
        for cam in CAMERAS:
            data_path = cams[cam]["data_path"]
            cam_paths[cam].append(data_path)
            if not sensors.exists(data_path):
                missing.append(cam)
        missing_cameras.append(missing)
        if missing:
            files = ", ".join(f"sensor_blobs/{split}/{cams[c]['data_path']}" for c in missing)
            reject(i, frame, f"missing image file(s) {files}; expected every camera file to exist (incomplete download?); kept for its pose only", "kept_pose_only")

    sel = np.flatnonzero(order_keep)
    frames = LogFrames(
        source=source,
        log_name=log_name,
        split=split,
        format_version=version,
        frame_index=np.array([i for i, _ in kept], dtype=np.int64),
        tokens=[f["token"] for _, f in kept],
        scene_tokens=[str(f["scene_token"]) for _, f in kept],
        frame_idx=np.array([int(f["frame_idx"]) for _, f in kept], dtype=np.int64),
        timestamp_us=np.array([int(f["timestamp"]) for _, f in kept], dtype=np.int64),
        map_location=[str(f["map_location"]) for _, f in kept],
        roadblock_ids=[[str(r) for r in f["roadblock_ids"]] for _, f in kept],
        translation=trans[sel],
        rotation=rot[sel],
        dynamic=dyn[sel],
        command=np.argmax(cmd[sel], axis=1).astype(np.int32) if len(sel) else np.zeros(0, np.int32),
        cam_paths=cam_paths,
        lidar_paths=[f.get("lidar_path") if isinstance(f.get("lidar_path"), str) else None for _, f in kept],
        missing_cameras=missing_cameras,
    )
    quarantine.sort(key=lambda q: (q.frame_index if q.frame_index is not None else -1))
    return LogReadResult(frames, quarantine, n_raw_frames=len(raw))


_SHAPES = (("ego2global_translation", (3,)), ("ego2global_rotation", (4,)),
           ("ego_dynamic_state", (4,)), ("driving_command", (4,)))


def _time_key(frame: Any) -> tuple[int, int]:
    ts = frame.get("timestamp") if isinstance(frame, dict) else None
    if isinstance(ts, (int, np.integer)) and not isinstance(ts, bool):
        return (0, int(ts))
    return (1, 0)


def _structure_problem(frame: Any) -> str | None:
    """Why a frame's structure is unusable, or None."""
    if not isinstance(frame, dict):
        return f"frame is a {type(frame).__name__}; expected a dict"
    missing = REQUIRED_KEYS - frame.keys()
    if missing:
        return f"missing keys {sorted(missing)}; expected every key of a NAVSIM v1.1 frame"
    if not isinstance(frame["token"], str) or not frame["token"]:
        return f"token {frame['token']!r} is not a non-empty string"
    if not isinstance(frame["timestamp"], (int, np.integer)) or isinstance(frame["timestamp"], bool):
        return f"timestamp {frame['timestamp']!r} is not an integer; expected Unix time in microseconds"
    if not isinstance(frame["frame_idx"], (int, np.integer)) or isinstance(frame["frame_idx"], bool):
        return f"frame_idx {frame['frame_idx']!r} is not an integer; expected the index within the scene"
    for key, shape in _SHAPES:
        value = frame[key]
        if type(value) is np.ndarray:  # the common case, without np.shape's overhead
            got = value.shape
        else:
            try:
                got = np.shape(value)
            except Exception:
                got = None
        if got != shape:
            return f"{key} has shape {got}; expected {shape}"
        kind = value.dtype.kind if type(value) is np.ndarray else np.asarray(value).dtype.kind
        if kind not in "biuf":
            return f"{key} holds non-numeric values {value!r}; expected numbers"
    roadblocks = frame["roadblock_ids"]
    if not isinstance(roadblocks, (list, tuple)):
        return f"roadblock_ids is a {type(roadblocks).__name__}; expected a list of strings"
    cams = frame["cams"]
    if not isinstance(cams, dict):
        return f"cams is a {type(cams).__name__}; expected a dict of the 8 cameras"
    if cams.keys() != CAMERA_SET:
        unknown = sorted(set(cams) - CAMERA_SET)
        absent = sorted(CAMERA_SET - set(cams))
        parts = []
        if unknown:
            parts.append(f"unknown camera key(s) {unknown}")
        if absent:
            parts.append(f"missing camera key(s) {absent}")
        return f"{' and '.join(parts)}; expected exactly {list(CAMERAS)}"
    for cam in CAMERAS:
        entry = cams[cam]
        if not isinstance(entry, dict) or not isinstance(entry.get("data_path"), str):
            return f"cams[{cam!r}] has no data_path string; expected a dict with data_path"
    return None


def _relative(path: Path, root: Path) -> str:
    try:
        return path.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return path.as_posix()
