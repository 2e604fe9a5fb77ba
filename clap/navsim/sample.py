"""A small NAVSIM-format sample: three logs, a geofence, tiny JPEGs.

``make demo`` ingests it and the tests use it, so it covers the cases ingestion
must handle on real downloads: two roadblocks in one log, a roadblock shared by
two logs, a curve, a time gap left by skipped frames and a missing image.
Deterministic: the same call writes the same bytes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from shapely.geometry import LineString, mapping

from clap.navsim.writer import make_frame, token_for, tiny_jpeg, write_camera_files, write_log

DT_US = 500_000  # 2 Hz
SAMPLE_SPLIT = "mini"


def arc_poses(n: int, start: tuple[float, float, float], speed: float, yaw_rate: float, dt: float = 0.5) -> np.ndarray:
    """(n, 3) global x, y, yaw of constant-speed, constant-yaw-rate driving."""
    x0, y0, yaw0 = start
    t = np.arange(n) * dt
    yaw = yaw0 + yaw_rate * t
    if abs(yaw_rate) < 1e-12:
        x = x0 + speed * t * np.cos(yaw0)
        y = y0 + speed * t * np.sin(yaw0)
    else:
        r = speed / yaw_rate
        x = x0 + r * (np.sin(yaw) - np.sin(yaw0))
        y = y0 - r * (np.cos(yaw) - np.cos(yaw0))
    return np.column_stack([x, y, yaw])


def drive(log_name: str, poses: np.ndarray, speed: float, *, t0_us: int = 1_620_000_000_000_000,
          roadblock_ids: tuple[str, ...] = (), scene_frames: int = 20, drop: frozenset[int] = frozenset(),
          command: int = 1) -> list[dict]:
    """Frames of one log along ``poses``; indices in ``drop`` are skipped (a time gap)."""
    frames = []
    kept = [i for i in range(len(poses)) if i not in drop]
    for k, i in enumerate(kept):
        scene = token_for(log_name, "scene", i // scene_frames)
        frames.append(
            make_frame(
                token=token_for(log_name, i),
                log_name=log_name,
                scene_token=scene,
                frame_idx=i % scene_frames,
                timestamp_us=t0_us + i * DT_US,
                pose=poses[i],
                velocity=(speed, 0.0),
                command=command,
                roadblock_ids=roadblock_ids,
                sample_prev=token_for(log_name, kept[k - 1]) if k > 0 else None,
                sample_next=token_for(log_name, kept[k + 1]) if k + 1 < len(kept) else None,
            )
        )
    return frames


@dataclass(frozen=True, slots=True)
class SampleDataset:
    root: Path
    split: str
    geofence: Path
    log_names: tuple[str, ...]
    missing_image: str  # sensor-relative path deliberately left out
    gap_log: str  # the log with a 1.5 s gap


def _corridor(poses: np.ndarray, start: int, stop: int, half_width: float = 6.0) -> dict:
    return mapping(LineString(poses[start:stop, :2]).buffer(half_width, cap_style="flat"))


def write_sample(root: str | Path) -> SampleDataset:
    root = Path(root)
    split = SAMPLE_SPLIT
    a = arc_poses(40, (1000.0, 2000.0, 0.3), 8.0, 0.0)
    b = arc_poses(30, (1500.0, 2500.0, -1.0), 8.0, 0.15)
    c = arc_poses(24, (1000.0 - 0.3, 2000.0 + 1.0, 0.3), 6.0, 0.0)
    logs = {
        "2021.05.12.22.00.38_veh-35_01008_01518": drive("2021.05.12.22.00.38_veh-35_01008_01518", a, 8.0,
                                                        roadblock_ids=("10001", "10002")),
        "2021.06.07.18.53.26_veh-26_00005_00427": drive("2021.06.07.18.53.26_veh-26_00005_00427", b, 8.0,
                                                        roadblock_ids=("20001",), drop=frozenset({14, 15}),
                                                        command=0),
        "2021.08.17.17.17.01_veh-45_02314_02798": drive("2021.08.17.17.17.01_veh-45_02314_02798", c, 6.0,
                                                        roadblock_ids=("10001",)),
    }
    missing = None
    for k, (name, frames) in enumerate(logs.items()):
        write_log(root, split, name, frames)
        for j, frame in enumerate(frames):
            jpeg = tiny_jpeg(seed=k * 1000 + j)
            cams = [cam for cam in frame["cams"]]
            if k == 2 and j == 10:
                cams.remove("CAM_F0")  # an incomplete download
                missing = frame["cams"]["CAM_F0"]["data_path"]
            write_camera_files(root, split, frame, jpeg, cameras=cams)
    features = [
        {"type": "Feature", "properties": {"roadblock_id": rb}, "geometry": geom}
        for rb, geom in (("rb-east-1", _corridor(a, 0, 21)), ("rb-east-2", _corridor(a, 20, 40)),
                         ("rb-curve", _corridor(b, 0, 30)))
    ]
    geofence = root / "maps" / "roadblocks.geojson"
    geofence.parent.mkdir(parents=True, exist_ok=True)
    geofence.write_text(json.dumps({"type": "FeatureCollection", "features": features}, indent=1))
    names = tuple(logs)
    return SampleDataset(root, split, geofence, names, missing, names[1])
