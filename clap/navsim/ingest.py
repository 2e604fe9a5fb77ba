"""One log file -> the rows it contributes to frames, samples, routes, annotations and quarantine."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from clap.navsim import CAMERAS
from clap.navsim.poses import yaw_from_quaternion
from clap.navsim.reader import LogFrames, QuarantineEntry, read_log
from clap.navsim.roadblocks import RoadblockStrategy
from clap.navsim.routes import route_spans
from clap.navsim.settings import IngestSettings
from clap.navsim.windows import heading_change, run_index, sample_mask, trajectories

_STR_LIST = pa.list_(pa.string())


@dataclass(frozen=True, slots=True)
class LogTables:
    frames: pa.Table
    samples: pa.Table
    routes: pa.Table
    annotations: pa.Table
    quarantine: pa.Table
    n_raw_frames: int

    def items(self) -> dict[str, pa.Table]:
        return {"frames": self.frames, "samples": self.samples, "routes": self.routes,
                "annotations": self.annotations, "quarantine": self.quarantine}


def nested_list_array(values: np.ndarray) -> pa.Array:
    """(S, R, C) float array -> Arrow list<list<float64>> without Python loops."""
    s, r, c = values.shape
    flat = pa.array(values.reshape(-1).astype(np.float64), type=pa.float64())
    inner = pa.ListArray.from_arrays(pa.array(np.arange(0, s * r * c + 1, c, dtype=np.int32)), flat)
    return pa.ListArray.from_arrays(pa.array(np.arange(0, s * r + 1, r, dtype=np.int32)), inner)


def ragged_rows(rows: list[np.ndarray], width: int) -> pa.Array:
    """Per row an (N_i, width) float array -> Arrow list<list<float64>>, N_i free per row."""
    counts = np.array([len(r) for r in rows], dtype=np.int64)
    flat = np.concatenate([r.reshape(-1) for r in rows]) if rows else np.zeros(0)
    inner = pa.ListArray.from_arrays(pa.array(np.arange(0, len(flat) + 1, width, dtype=np.int32)),
                                     pa.array(flat.astype(np.float64), pa.float64()))
    return pa.ListArray.from_arrays(pa.array(np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)), inner)


def annotations_table(f: LogFrames, split: str) -> pa.Table:
    """One row per frame that carries a scene (a frame without ``anns`` has none, which differs from an empty one)."""
    rows = [(token, scene) for token, scene in zip(f.tokens, f.scenes) if scene is not None]
    return pa.table(
        {
            "token": pa.array([t for t, _ in rows], pa.string()),
            "log_name": pa.array([f.log_name] * len(rows), pa.string()),
            "split": pa.array([split] * len(rows), pa.string()),
            "n_boxes": pa.array([len(s) for _, s in rows], pa.int32()),
            "n_dropped": pa.array([s.dropped for _, s in rows], pa.int32()),
            "names": pa.array([s.names for _, s in rows], _STR_LIST),
            "track_tokens": pa.array([s.track_tokens for _, s in rows], _STR_LIST),
            "instance_tokens": pa.array([s.instance_tokens for _, s in rows], _STR_LIST),
            "boxes": ragged_rows([s.boxes for _, s in rows], 7),
            "velocities": ragged_rows([s.velocities for _, s in rows], 3),
        }
    )


def quarantine_table(entries: list[QuarantineEntry], split: str, stage: str = "ingest") -> pa.Table:
    return pa.table(
        {
            "stage": pa.array([stage] * len(entries), pa.string()),
            "split": pa.array([split] * len(entries), pa.string()),
            "source": pa.array([e.source for e in entries], pa.string()),
            "log_name": pa.array([e.log_name for e in entries], pa.string()),
            "frame_index": pa.array([e.frame_index for e in entries], pa.int64()),
            "token": pa.array([e.token for e in entries], pa.string()),
            "action": pa.array([e.action for e in entries], pa.string()),
            "reason": pa.array([e.reason for e in entries], pa.string()),
        }
    )


def ingest_log(path: Path, navsim_root: Path, settings: IngestSettings, strategy: RoadblockStrategy) -> LogTables:
    """Read, validate and derive everything one log contributes. Raises only for I/O errors."""
    result = read_log(path, navsim_root, settings.split, trusted_pickle=settings.trusted_pickle)
    frames = result.frames
    if frames is None:
        frames = _empty_frames(result, path, settings.split)
    return _tables(frames, result.quarantine, navsim_root, settings, strategy, result.n_raw_frames)


def _tables(f: LogFrames, quarantine: list[QuarantineEntry], navsim_root: Path,
            settings: IngestSettings, strategy: RoadblockStrategy, n_raw: int) -> LogTables:
    n = len(f)
    heading = yaw_from_quaternion(f.rotation) if n else np.zeros(0)
    poses = np.column_stack([f.translation[:, 0], f.translation[:, 1], heading]) if n else np.zeros((0, 3))
    runs = run_index(f.timestamp_us, settings.max_gap_s)
    has_cams = np.array([not m for m in f.missing_cameras], dtype=bool)
    is_sample = sample_mask(runs, has_cams)
    roadblock = strategy.assign(poses[:, :2], f.roadblock_ids, heading=poses[:, 2])
    spans = route_spans(runs, roadblock, settings.max_route_frames)
    split = settings.split

    route_of: list[str | None] = [None] * n
    route_rows = {k: [] for k in ("route_id", "roadblock_id", "tokens", "start_us", "end_us", "n_frames")}
    for span in spans:
        rid = f"{f.log_name}:{f.tokens[span.start]}"
        for i in range(span.start, span.stop):
            route_of[i] = rid
        route_rows["route_id"].append(rid)
        route_rows["roadblock_id"].append(span.roadblock_id)
        route_rows["tokens"].append(f.tokens[span.start:span.stop])
        route_rows["start_us"].append(int(f.timestamp_us[span.start]))
        route_rows["end_us"].append(int(f.timestamp_us[span.stop - 1]))
        route_rows["n_frames"].append(span.stop - span.start)

    sensor_root = str((navsim_root / "sensor_blobs" / split).resolve())
    frames_columns = {
        "token": pa.array(f.tokens, pa.string()),
        "log_name": pa.array([f.log_name] * n, pa.string()),
        "split": pa.array([split] * n, pa.string()),
        "source": pa.array([f.source] * n, pa.string()),
        "scene_token": pa.array(f.scene_tokens, pa.string()),
        "frame_idx": pa.array(f.frame_idx, pa.int64()),
        "timestamp_us": pa.array(f.timestamp_us, pa.int64()),
        "x": pa.array(poses[:, 0], pa.float64()),
        "y": pa.array(poses[:, 1], pa.float64()),
        "heading": pa.array(poses[:, 2], pa.float64()),
        "vx": pa.array(f.dynamic[:, 0], pa.float64()),
        "vy": pa.array(f.dynamic[:, 1], pa.float64()),
        "ax": pa.array(f.dynamic[:, 2], pa.float64()),
        "ay": pa.array(f.dynamic[:, 3], pa.float64()),
        "speed": pa.array(np.hypot(f.dynamic[:, 0], f.dynamic[:, 1]), pa.float64()),
        "heading_change": pa.array(heading_change(poses[:, 2], runs), pa.float64(), from_pandas=True),
        "driving_command": pa.array(f.command, pa.int32()),
        "roadblock_ids": pa.array(f.roadblock_ids, _STR_LIST),
        "roadblock_id": pa.array(roadblock, pa.string()),
        "map_location": pa.array(f.map_location, pa.string()),
        "sensor_root": pa.array([sensor_root] * n, pa.string()),
        **{cam.lower(): pa.array(f.cam_paths[cam], pa.string()) for cam in CAMERAS},
        "lidar_path": pa.array(f.lidar_paths, pa.string()),
        "missing_cameras": pa.array(f.missing_cameras, _STR_LIST),
        "run_index": pa.array(runs, pa.int32()),
        "is_sample": pa.array(is_sample, pa.bool_()),
    }

    sample_idx = np.flatnonzero(is_sample)
    history, future = trajectories(poses, sample_idx) if len(sample_idx) else (np.zeros((0, 4, 3)), np.zeros((0, 8, 3)))
    samples_columns = {
        "token": pa.array([f.tokens[i] for i in sample_idx], pa.string()),
        "log_name": pa.array([f.log_name] * len(sample_idx), pa.string()),
        "split": pa.array([split] * len(sample_idx), pa.string()),
        "route_id": pa.array([route_of[i] for i in sample_idx], pa.string()),
        "roadblock_id": pa.array([roadblock[i] for i in sample_idx], pa.string()),
        "timestamp_us": pa.array(f.timestamp_us[sample_idx], pa.int64()),
        "history": nested_list_array(history),
        "future": nested_list_array(future),
    }
    routes_columns = {
        "route_id": pa.array(route_rows["route_id"], pa.string()),
        "log_name": pa.array([f.log_name] * len(spans), pa.string()),
        "split": pa.array([split] * len(spans), pa.string()),
        "roadblock_id": pa.array(route_rows["roadblock_id"], pa.string()),
        "tokens": pa.array(route_rows["tokens"], _STR_LIST),
        "start_us": pa.array(route_rows["start_us"], pa.int64()),
        "end_us": pa.array(route_rows["end_us"], pa.int64()),
        "n_frames": pa.array(route_rows["n_frames"], pa.int32()),
    }
    return LogTables(
        frames=pa.table(frames_columns),
        samples=pa.table(samples_columns),
        routes=pa.table(routes_columns),
        annotations=annotations_table(f, split),
        quarantine=quarantine_table(quarantine, split),
        n_raw_frames=n_raw,
    )


def _empty_frames(result, path: Path, split: str) -> LogFrames:
    source = result.quarantine[0].source if result.quarantine else path.name
    z = lambda *shape: np.zeros(shape)  # noqa: E731
    return LogFrames(
        source=source, log_name=path.stem, split=split, format_version="unreadable",
        frame_index=np.zeros(0, np.int64), tokens=[], scene_tokens=[], frame_idx=np.zeros(0, np.int64),
        timestamp_us=np.zeros(0, np.int64), map_location=[], roadblock_ids=[], translation=z(0, 3),
        rotation=z(0, 4), dynamic=z(0, 4), command=np.zeros(0, np.int32),
        cam_paths={cam: [] for cam in CAMERAS}, lidar_paths=[], missing_cameras=[], scenes=[],
    )
