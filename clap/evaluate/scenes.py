"""Each planner sample's scene over its 4 s horizon, from the catalog's annotations: the boxes of the frame and of
its 8 later frames, moved into the sample's ego frame by the logged future poses."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

from clap.evaluate.safety import Scene, boxes_in_frame, velocities_in_frame

HORIZON = 8


def sample_scenes(frames: pd.DataFrame, samples: pd.DataFrame, annotations: pd.DataFrame) -> dict[str, Scene | None]:
    """``frames``: token, log_name, timestamp_us; ``samples``: token, future (8, 3); ``annotations``: the table's
    rows. A sample gets None where one of its 9 frames has no scene or lost boxes to quarantine: it cannot be
    checked whole."""
    rows: Mapping[str, tuple] = {
        a.token: (a.n_dropped, np.asarray(list(a.boxes), dtype=np.float64).reshape(-1, 7),
                  np.asarray(list(a.velocities), dtype=np.float64).reshape(-1, 3), list(a.names), list(a.track_tokens))
        for a in annotations.itertuples(index=False)}
    order = frames.sort_values(["log_name", "timestamp_us"])
    later: dict[str, list[str]] = {}
    for _, group in order.groupby("log_name", sort=False):
        tokens = group.token.tolist()
        for i, t in enumerate(tokens):
            later[t] = tokens[i:i + HORIZON + 1]
    out: dict[str, Scene | None] = {}
    for s in samples.itertuples(index=False):
        chain = later.get(s.token, [])
        if len(chain) != HORIZON + 1 or any(t not in rows or rows[t][0] for t in chain):
            out[s.token] = None
            continue
        future = np.asarray([list(p) for p in s.future], dtype=np.float64)
        poses = np.vstack([np.zeros(3), future])
        corners, vels, names, tracks = [], [], [], []
        for t, pose in zip(chain, poses):
            _, boxes, velocities, n, trk = rows[t]
            corners.append(boxes_in_frame(boxes, pose))
            vels.append(velocities_in_frame(velocities, pose))
            names.append(n)
            tracks.append(trk)
        out[s.token] = Scene(corners, vels, names, tracks)
    return out
