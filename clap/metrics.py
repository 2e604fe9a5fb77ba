"""Trajectory metrics shared by every stage: ADE@4s and FDE@4s as the CLAP paper uses them.

NAVSIM's official metric is PDMS; the devkit has no ADE. Here, for an (8, 3)
trajectory at 0.5 s steps (x, y, heading in the current ego frame):
ADE@4s = mean over the 8 waypoints of the Euclidean (x, y) error, heading ignored;
FDE@4s = the (x, y) error of the last waypoint.
"""

from __future__ import annotations

import numpy as np

N_WAYPOINTS = 8
STEP_S = 0.5


def _errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    pred, gt = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape or pred.shape[-2:] != (N_WAYPOINTS, 3):
        raise ValueError(f"expected matching (..., {N_WAYPOINTS}, 3) trajectories, got {pred.shape} and {gt.shape}")
    return np.linalg.norm(pred[..., :2] - gt[..., :2], axis=-1)


def ade(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(...,) mean (x, y) error over the 8 waypoints."""
    return _errors(pred, gt).mean(axis=-1)


def fde(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(...,) (x, y) error of the 4.0 s waypoint."""
    return _errors(pred, gt)[..., -1]


def constant_velocity(speed: np.ndarray) -> np.ndarray:
    """(..., 8, 3) straight-ahead trajectory at the current speed: [(k+1) * 0.5 * |v|, 0, 0]."""
    speed = np.abs(np.asarray(speed, dtype=np.float64))
    steps = STEP_S * np.arange(1, N_WAYPOINTS + 1)
    out = np.zeros(speed.shape + (N_WAYPOINTS, 3))
    out[..., 0] = speed[..., None] * steps
    return out
