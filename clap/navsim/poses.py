"""Pose math exactly as the NAVSIM devkit computes it (vectorised over frames)."""

from __future__ import annotations

import numpy as np


def wrap_angle(theta: np.ndarray | float) -> np.ndarray:
    """Map angles to (-pi, pi] the way the devkit does: atan2(sin, cos)."""
    theta = np.asarray(theta, dtype=np.float64)
    return np.arctan2(np.sin(theta), np.cos(theta))


def yaw_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Yaw of (w, x, y, z) quaternions, as pyquaternion's ``yaw_pitch_roll[0]``.

    q: (..., 4) in (w, x, y, z) order; normalised here, since logs store them
    rounded. Returns (...,) radians.
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z - x * y), 1.0 - 2.0 * (y * y + z * z))


def relative_se2(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Poses expressed in the frame of ``origin``.

    poses: (..., N, 3) global x, y, heading; origin: (..., 3) broadcastable
    against poses[..., 0, :]. Returns (..., N, 3): x forward, y left, heading
    wrapped to (-pi, pi].
    """
    poses = np.asarray(poses, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)[..., None, :]
    dx = poses[..., 0] - origin[..., 0]
    dy = poses[..., 1] - origin[..., 1]
    cos_t, sin_t = np.cos(origin[..., 2]), np.sin(origin[..., 2])
    out = np.empty(poses.shape, dtype=np.float64)
    out[..., 0] = cos_t * dx + sin_t * dy
    out[..., 1] = -sin_t * dx + cos_t * dy
    out[..., 2] = wrap_angle(poses[..., 2] - origin[..., 2])
    return out
