"""Write NAVSIM v1.1 logs: frame dicts with every key of the format, pickles, camera files.

Used by the test fixtures, the demo sample, the ingestion benchmark and the
synthetic world. Writes are atomic (temporary name, then rename), so a reader
never sees half a pickle.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from clap.errors import disk_full, is_disk_full
from clap.faults import commit_point
from clap.navsim import CAMERAS

# Mounting yaw of each camera (rad, ego frame, counter-clockwise from forward),
# in the order nuPlan's rig names them.
CAMERA_YAW = {
    "CAM_F0": 0.0, "CAM_L0": np.radians(55), "CAM_L1": np.radians(110), "CAM_L2": np.radians(160),
    "CAM_R0": np.radians(-55), "CAM_R1": np.radians(-110), "CAM_R2": np.radians(-160), "CAM_B0": np.pi,
}
LIDAR_TO_EGO = np.array([1.5, 0.0, 1.8])  # lidar mount, metres from the rear axle


def token_for(*parts: Any) -> str:
    """A deterministic 16-hex token, like nuPlan's."""
    return hashlib.blake2b("/".join(map(str, parts)).encode(), digest_size=8).hexdigest()


def quaternion_from_yaw(yaw: float) -> np.ndarray:
    """(4,) w, x, y, z of a rotation about z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def _rotz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def default_intrinsic(width: int = 1920, height: int = 1080) -> np.ndarray:
    focal = 0.8 * width  # about 64 degrees horizontal field of view, like nuPlan's rig
    return np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])


def camera_calibration(cam: str, width: int = 1920, height: int = 1080) -> dict[str, np.ndarray]:
    """Extrinsics relative to the lidar and intrinsics of one camera.

    Camera axes follow OpenCV (x right, y down, z forward); the rotation maps
    camera-frame vectors into the lidar frame.
    """
    cam_to_body = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    rotation = _rotz(CAMERA_YAW[cam]) @ cam_to_body
    mount = np.array([1.7, 0.0, 1.6]) + _rotz(CAMERA_YAW[cam]) @ np.array([0.3, 0.0, 0.0])
    return {
        "sensor2lidar_rotation": rotation,
        "sensor2lidar_translation": mount - LIDAR_TO_EGO,
        "cam_intrinsic": default_intrinsic(width, height),
        "distortion": np.zeros(5),
    }


def make_frame(
    *,
    token: str,
    log_name: str,
    scene_token: str,
    frame_idx: int,
    timestamp_us: int,
    pose: Sequence[float],  # global x, y, yaw
    velocity: Sequence[float] = (0.0, 0.0),  # ego frame vx, vy
    acceleration: Sequence[float] = (0.0, 0.0),
    command: int = 1,  # 0 left, 1 straight, 2 right, 3 unknown
    roadblock_ids: Sequence[str] = (),
    map_location: str = "us-nv-las-vegas-strip",
    sample_prev: str | None = None,
    sample_next: str | None = None,
    calibration: Mapping[str, Mapping[str, np.ndarray]] | None = None,
    anns: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """One frame dict with every key of a NAVSIM v1.1 log."""
    x, y, yaw = (float(v) for v in pose)
    q = quaternion_from_yaw(yaw)
    translation = np.array([x, y, 0.0])
    ego2global = np.eye(4)
    ego2global[:3, :3] = _rotz(yaw)
    ego2global[:3, 3] = translation
    lidar2ego = np.eye(4)
    lidar2ego[:3, 3] = LIDAR_TO_EGO
    one_hot = np.zeros(4, dtype=np.int64)
    one_hot[command] = 1
    vx, vy = (float(v) for v in velocity)
    ax, ay = (float(v) for v in acceleration)
    cams = {}
    for cam in CAMERAS:
        calib = calibration[cam] if calibration else camera_calibration(cam)
        cams[cam] = {"data_path": f"{log_name}/{cam}/{token}.jpg", **{k: np.asarray(v) for k, v in calib.items()}}
    if anns is None:
        anns = {
            "gt_boxes": np.zeros((0, 7)), "gt_names": np.zeros(0, dtype="<U16"),
            "gt_velocity_3d": np.zeros((0, 3)), "instance_tokens": [], "track_tokens": [],
        }
    can_bus = np.zeros(18)
    can_bus[0:3] = translation
    can_bus[3:7] = q
    can_bus[7:9] = (ax, ay)
    can_bus[10:12] = (vx, vy)
    return {
        "token": token,
        "frame_idx": int(frame_idx),
        "timestamp": int(timestamp_us),
        "log_name": log_name,
        "log_token": token_for("log", log_name),
        "vehicle_name": "veh-00",
        "scene_name": f"scene-{scene_token[:6]}",
        "scene_token": scene_token,
        "map_location": map_location,
        "roadblock_ids": list(roadblock_ids),
        "can_bus": can_bus,
        "ego2global_translation": translation,
        "ego2global_rotation": q,
        "ego_dynamic_state": [vx, vy, ax, ay],
        "driving_command": one_hot,
        "traffic_lights": [],
        "lidar_path": f"{log_name}/MergedPointCloud/{token}.pcd",
        "lidar2ego_translation": LIDAR_TO_EGO.copy(),
        "lidar2ego_rotation": np.array([1.0, 0.0, 0.0, 0.0]),
        "ego2global": ego2global,
        "lidar2ego": lidar2ego,
        "lidar2global": ego2global @ lidar2ego,
        "sample_prev": sample_prev,
        "sample_next": sample_next,
        "cams": cams,
        "anns": dict(anns),
    }


def atomic_write_bytes(path: Path, data: bytes, point: str | None = None, what: str = "a file") -> None:
    """Write ``data`` under a temporary name, then rename it to ``path``; ``point`` names the write as a commit point
    (clap.faults) just before and just after the rename; ``what`` says what it is when the disk is full."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        try:
            tmp.write_bytes(data)
        except OSError as exc:
            if is_disk_full(exc):
                raise disk_full(path, what) from exc
            raise
        if point:
            commit_point(f"{point}:written")
        os.replace(tmp, path)
        if point:
            commit_point(f"{point}:renamed")
    finally:
        if tmp.exists():
            tmp.unlink()


def write_log(root: Path, split: str, log_name: str, frames: list[Any], protocol: int = pickle.HIGHEST_PROTOCOL) -> Path:
    """Write ``<root>/navsim_logs/<split>/<log_name>.pkl`` atomically."""
    path = Path(root) / "navsim_logs" / split / f"{log_name}.pkl"
    atomic_write_bytes(path, pickle.dumps(frames, protocol=protocol))
    return path


def tiny_jpeg(width: int = 16, height: int = 9, seed: int = 0) -> bytes:
    """A valid JPEG of noise, small enough to write by the hundred thousand."""
    rng = np.random.default_rng(seed)
    ok, buf = cv2.imencode(".jpg", rng.integers(0, 255, (height, width, 3), dtype=np.uint8))
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG")
    return buf.tobytes()


def write_camera_files(root: Path, split: str, frame: Mapping[str, Any], jpeg: bytes | Mapping[str, bytes],
                       cameras: Sequence[str] = CAMERAS, link_to: Path | None = None) -> None:
    """Write the frame's camera files (one JPEG for all, or one per camera).

    ``link_to`` hard-links every file to one existing JPEG instead: a benchmark
    needs a million directory entries, not a million copies.
    """
    base = Path(root) / "sensor_blobs" / split
    for cam in cameras:
        target = base / frame["cams"][cam]["data_path"]
        target.parent.mkdir(parents=True, exist_ok=True)
        if link_to is not None:
            os.link(link_to, target)
        else:
            atomic_write_bytes(target, jpeg[cam] if isinstance(jpeg, Mapping) else jpeg)
