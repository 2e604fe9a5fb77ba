"""Safety sub-scores of one planned trajectory against its scene, shaped like NAVSIM's PDM score.

A trajectory is 8 ego poses (x, y, heading of the rear axle) at 0.5 .. 4.0 s in the frame's ego frame. The scene at
step k is the annotated boxes of the k-th later frame of the log, moved into the frame's ego frame: the objects at
their logged future poses (NAVSIM's non-reactive agents). Sub-scores:

- **no collision** (``nc``): 1, or 0 after an at-fault collision with a vehicle, pedestrian or bicycle, 0.5 with
  anything else; a collision is not the ego's fault while it stands still or when it is hit from behind, and an
  object the ego already overlaps at 0 s is ignored (NAVSIM's rules);
- **drivable area** (``dac``): 1 when every corner of the ego's footprint at every step lies on the drivable area;
- **ego progress** (``ep``): how far along the ground truth's path the plan gets, as a share of the ground truth's
  own progress (1 where the ground truth moves less than 5 m);
- **time to collision** (``ttc``): 0 when, at some step, holding both the ego's and an object's velocity for 0.5 or
  1.0 s makes them collide in front of the ego;
- **comfort** (``comfort``): 1 when accelerations, jerks and yaw rates stay within NAVSIM's bounds;
- ``pdm = nc * dac * (5 ep + 5 ttc + 2 comfort) / 12``.

Where it differs from NAVSIM (docs/evaluation.md): the plan is scored as given (NAVSIM first tracks it with an LQR
controller at 10 Hz), at 2 Hz, from the plan alone (the ego's speed now is taken as the plan's first step's, so a
plan that brakes hard within its first half second is not seen doing so), and progress is measured against the
ground truth's path (NAVSIM's against the PDM-Closed planner's).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

DT = 0.5  # s between poses
AGENT_CLASSES = frozenset({"vehicle", "pedestrian", "bicycle"})
STOPPED_SPEED = 0.05  # m/s: the ego stands still
PROGRESS_FLOOR_M = 5.0
TTC_HORIZONS_S = (0.5, 1.0)
# NAVSIM's comfort bounds (m/s^2, m/s^3, rad/s, rad/s^2)
MAX_LON_ACCEL, MIN_LON_ACCEL = 2.40, -4.05
MAX_LAT_ACCEL = 4.89
MAX_JERK, MAX_LON_JERK = 8.37, 4.13
MAX_YAW_RATE, MAX_YAW_ACCEL = 0.95, 1.93


@dataclass(frozen=True, slots=True)
class EgoShape:
    """The ego's footprint about its rear axle; NAVSIM's vehicle (a Chrysler Pacifica) by default."""

    length: float = 5.176
    width: float = 2.297
    rear_axle_to_centre: float = 1.461


@dataclass(frozen=True, slots=True)
class SafetyScore:
    nc: float
    dac: float | None  # None: no drivable area to check against
    ep: float
    ttc: float
    comfort: float
    collided_with: str | None  # the class of the first at-fault collision's object

    @property
    def pdm(self) -> float | None:
        if self.dac is None:
            return None
        return self.nc * self.dac * (5 * self.ep + 5 * self.ttc + 2 * self.comfort) / 12


def footprint(poses: np.ndarray, ego: EgoShape = EgoShape()) -> np.ndarray:
    """(..., 3) rear-axle poses -> (..., 4, 2) corners of the ego's footprint."""
    poses = np.asarray(poses, dtype=np.float64)
    h = poses[..., 2]
    cx = poses[..., 0] + ego.rear_axle_to_centre * np.cos(h)
    cy = poses[..., 1] + ego.rear_axle_to_centre * np.sin(h)
    return rectangles(np.stack([cx, cy], -1), ego.length, ego.width, h)


def rectangles(centre: np.ndarray, length, width, yaw) -> np.ndarray:
    """Corners (..., 4, 2) of rectangles, counter-clockwise from front left."""
    lon = np.array([1.0, -1.0, -1.0, 1.0]) * 0.5
    lat = np.array([1.0, 1.0, -1.0, -1.0]) * 0.5
    length, width, yaw = (np.asarray(v, dtype=np.float64)[..., None] for v in (length, width, yaw))
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = lon * length, lat * width
    return np.stack([centre[..., 0:1] + c * dx - s * dy, centre[..., 1:2] + s * dx + c * dy], -1)


def overlaps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether convex quadrilaterals a (..., 4, 2) and b (..., 4, 2) overlap (separating axes); broadcasts."""
    a, b = np.broadcast_arrays(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
    hit = np.ones(a.shape[:-2], dtype=bool)
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=-2) - poly
        axes = np.stack([-edges[..., 1], edges[..., 0]], -1)  # (..., 4, 2) edge normals
        pa = np.einsum("...kd,...jd->...kj", axes, a)  # (..., 4 axes, 4 corners)
        pb = np.einsum("...kd,...jd->...kj", axes, b)
        separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
        hit &= ~separated.any(-1)
    return hit


def boxes_in_frame(boxes: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(M, 7) boxes of a frame whose ego pose is ``pose`` (x, y, heading in the reference frame) -> (M, 4, 2)
    corners in the reference frame."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    centre = np.stack([pose[0] + c * boxes[:, 0] - s * boxes[:, 1], pose[1] + s * boxes[:, 0] + c * boxes[:, 1]], -1)
    return rectangles(centre, boxes[:, 3], boxes[:, 4], boxes[:, 6] + pose[2])


def velocities_in_frame(velocities: np.ndarray, pose: np.ndarray) -> np.ndarray:
    v = np.asarray(velocities, dtype=np.float64).reshape(-1, 3)[:, :2]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], -1)


@dataclass(frozen=True, slots=True)
class Scene:
    """The objects at each step, in the frame's ego frame: per step (M_k, 4, 2) corners, (M_k, 2) velocities,
    M_k classes and track tokens; step 0 is the frame itself."""

    corners: list[np.ndarray]
    velocities: list[np.ndarray]
    names: list[list[str]]
    tracks: list[list[str]]


def ego_velocities(traj: np.ndarray) -> np.ndarray:
    """(8, 3) poses -> (8, 2) velocity at each pose, backward differences from the origin."""
    xy = np.vstack([np.zeros(2), traj[:, :2]])
    return np.diff(xy, axis=0) / DT


def score(traj: np.ndarray, gt: np.ndarray, scene: Scene,
          on_drivable: Callable[[np.ndarray], np.ndarray] | None, ego: EgoShape = EgoShape()) -> SafetyScore:
    """Sub-scores of ``traj`` (8, 3) against ``scene``; ``gt`` (8, 3) the logged future; ``on_drivable`` maps
    (N, 2) points of the ego frame to whether each is on the drivable area (None: not checked)."""
    traj = np.asarray(traj, dtype=np.float64)
    poses = np.vstack([np.zeros(3), traj])  # step 0: the ego now
    feet = footprint(poses, ego)  # (9, 4, 2)
    vel = np.vstack([ego_velocities(traj)[:1], ego_velocities(traj)])  # at step 0 the first step's
    speed = np.linalg.norm(vel, axis=1)
    already = set()
    if len(scene.tracks[0]):
        already = {t for t, hit in zip(scene.tracks[0], overlaps(feet[0][None], scene.corners[0])) if hit}

    # every overlap test of the frame in two array calls (collisions, then time to collision), the per-object
    # rules below then read them in step order: scoring ran one small call per step and horizon, and the calls'
    # fixed cost was most of an evaluation's time
    steps = [k for k in range(1, len(poses)) if len(scene.corners[k])]
    hits = _each_overlaps([(feet[k], scene.corners[k]) for k in steps])
    ahead = [(k, h) for k in steps if speed[k] >= STOPPED_SPEED for h in TTC_HORIZONS_S]
    moved = [scene.corners[k] + (scene.velocities[k] * h)[:, None, :] for k, h in ahead]
    close = _each_overlaps([(feet[k] + vel[k] * h, m) for (k, h), m in zip(ahead, moved)])
    ttc_of = {kh: (m, c) for kh, m, c in zip(ahead, moved, close)}

    nc, first = 1.0, None
    ttc = 1.0
    for k, hit in zip(steps, hits):
        corners = scene.corners[k]
        for j in np.flatnonzero(hit):
            track, name = scene.tracks[k][j], scene.names[k][j]
            if track in already or speed[k] < STOPPED_SPEED or _from_behind(poses[k], corners[j], ego):
                already.add(track)  # one collision per object, as NAVSIM counts them
                continue
            already.add(track)
            penalty = 0.0 if name in AGENT_CLASSES else 0.5
            if penalty < nc:
                nc, first = penalty, name
        if ttc and speed[k] >= STOPPED_SPEED:
            for horizon in TTC_HORIZONS_S:
                moved_k, close_k = ttc_of[(k, horizon)]
                front = [j for j in np.flatnonzero(close_k) if scene.tracks[k][j] not in already
                         and not _from_behind(poses[k], moved_k[j], ego)]
                if front:
                    ttc = 0.0
                    break

    dac = None
    if on_drivable is not None:
        dac = float(np.all(on_drivable(feet[1:].reshape(-1, 2))))
    return SafetyScore(nc=nc, dac=dac, ep=progress(traj, gt), ttc=ttc, comfort=comfort(traj), collided_with=first)


def _each_overlaps(pairs: list[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
    """For each (quadrilateral (4, 2), quadrilaterals (M, 4, 2)) pair: whether the one overlaps each of the M, every
    pair in one call of ``overlaps``."""
    if not pairs:
        return []
    a = np.concatenate([np.repeat(one[None], len(many), 0) for one, many in pairs])
    b = np.concatenate([many for _, many in pairs])
    return np.split(overlaps(a, b), np.cumsum([len(many) for _, many in pairs])[:-1])


def _from_behind(pose: np.ndarray, corners: np.ndarray, ego: EgoShape) -> bool:
    """The object's centre lies behind the ego's rear axle: it ran into the ego, not the ego into it."""
    centre = corners.mean(0) - pose[:2]
    lon = centre[0] * np.cos(pose[2]) + centre[1] * np.sin(pose[2])
    return bool(lon < 0.0)


def progress(traj: np.ndarray, gt: np.ndarray) -> float:
    """How far along the ground truth's path (from the origin through its poses) the plan's last pose gets, over
    the ground truth's length; 1 where that length is under 5 m."""
    path = np.vstack([np.zeros(2), np.asarray(gt, dtype=np.float64)[:, :2]])
    seg = np.diff(path, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    total = float(lengths.sum())
    if total < PROGRESS_FLOOR_M:
        return 1.0
    end = np.asarray(traj, dtype=np.float64)[-1, :2]
    # the arc length of the nearest point of the path
    t = np.clip(np.einsum("ij,ij->i", end - path[:-1], seg) / np.maximum(lengths**2, 1e-12), 0.0, 1.0)
    nearest = path[:-1] + t[:, None] * seg
    k = int(np.argmin(np.linalg.norm(nearest - end, axis=1)))
    along = float(lengths[:k].sum() + t[k] * lengths[k])
    return 1.0 if along >= total - 1e-6 else float(max(along, 0.0) / total)  # the end itself, not 1 - 1e-16


def comfort_exceeded(traj: np.ndarray) -> list[str]:
    """The NAVSIM comfort bounds the plan exceeds, by name (empty: comfortable)."""
    poses = np.vstack([np.zeros(3), np.asarray(traj, dtype=np.float64)])
    vel = np.diff(poses[:, :2], axis=0) / DT  # (8, 2) between poses
    heading = np.unwrap(poses[:, 2])
    yaw_rate = np.diff(heading) / DT
    c, s = np.cos(heading[1:]), np.sin(heading[1:])
    acc = np.diff(vel, axis=0) / DT  # (7, 2)
    lon = acc[:, 0] * c[1:] + acc[:, 1] * s[1:]
    lat = -acc[:, 0] * s[1:] + acc[:, 1] * c[1:]
    jerk = np.diff(acc, axis=0) / DT
    lon_jerk = np.diff(lon) / DT
    yaw_accel = np.diff(yaw_rate) / DT
    checks = {"acceleration": lon.max(initial=0) > MAX_LON_ACCEL,
              "deceleration": lon.min(initial=0) < MIN_LON_ACCEL,
              "lateral": np.abs(lat).max(initial=0) > MAX_LAT_ACCEL,
              "jerk": np.linalg.norm(jerk, axis=1).max(initial=0) > MAX_JERK,
              "longitudinal jerk": np.abs(lon_jerk).max(initial=0) > MAX_LON_JERK,
              "yaw rate": np.abs(yaw_rate).max(initial=0) > MAX_YAW_RATE,
              "yaw acceleration": np.abs(yaw_accel).max(initial=0) > MAX_YAW_ACCEL}
    return [name for name, exceeded in checks.items() if exceeded]


def comfort(traj: np.ndarray) -> float:
    """1 when the plan's accelerations, jerks and yaw rates stay within NAVSIM's bounds, else 0."""
    return float(not comfort_exceeded(traj))
