"""Gap-free runs, planner samples and their history/future trajectories.

NAVSIM's own windowing slides over the frame list and ignores timestamps; a
window there can span a gap left by skipped frames. Here a window never does:
frames are first split into runs wherever consecutive timestamps differ by more
than ``max_gap_s``, and a sample needs its whole window inside one run.
"""

from __future__ import annotations

import numpy as np

from clap.navsim.poses import relative_se2, wrap_angle

N_HISTORY = 4  # frames c-3..c; the current frame is the last history frame
N_FUTURE = 8  # frames c+1..c+8 at 0.5 s: 4 s


def run_index(timestamp_us: np.ndarray, max_gap_s: float) -> np.ndarray:
    """(N,) int32 index of the gap-free run each frame belongs to (timestamps increasing)."""
    if len(timestamp_us) == 0:
        return np.zeros(0, dtype=np.int32)
    gaps = np.diff(timestamp_us) > max_gap_s * 1e6
    return np.concatenate([[0], np.cumsum(gaps)]).astype(np.int32)


def _position_in_run(runs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(frames before this one, frames after it) within the same run, each (N,)."""
    n = len(runs)
    idx = np.arange(n)
    starts = np.flatnonzero(np.r_[True, runs[1:] != runs[:-1]])
    lengths = np.diff(np.r_[starts, n])
    start_of = np.repeat(starts, lengths)
    end_of = np.repeat(starts + lengths - 1, lengths)
    return idx - start_of, end_of - idx


def sample_mask(runs: np.ndarray, has_all_cameras: np.ndarray,
                n_history: int = N_HISTORY, n_future: int = N_FUTURE) -> np.ndarray:
    """(N,) bool: n_history-1 earlier and n_future later frames in the same run, cameras present."""
    before, after = _position_in_run(runs)
    return (before >= n_history - 1) & (after >= n_future) & has_all_cameras


def heading_change(heading: np.ndarray, runs: np.ndarray) -> np.ndarray:
    """(N,) wrapped yaw change since the previous frame; NaN where a run starts."""
    out = np.full(len(heading), np.nan)
    if len(heading) > 1:
        same = runs[1:] == runs[:-1]
        out[1:] = np.where(same, wrap_angle(np.diff(heading)), np.nan)
    return out


def trajectories(poses: np.ndarray, samples: np.ndarray,
                 n_history: int = N_HISTORY, n_future: int = N_FUTURE) -> tuple[np.ndarray, np.ndarray]:
    """History (S, n_history, 3) and future (S, n_future, 3) in each sample's ego frame.

    poses: (N, 3) global x, y, heading; samples: (S,) frame indices whose windows
    lie inside one run (``sample_mask``).
    """
    samples = np.asarray(samples, dtype=np.int64)
    hist_idx = samples[:, None] + np.arange(-(n_history - 1), 1)[None, :]
    fut_idx = samples[:, None] + np.arange(1, n_future + 1)[None, :]
    origin = poses[samples]
    return relative_se2(poses[hist_idx], origin), relative_se2(poses[fut_idx], origin)
