"""Scenario truth per frame, defined without any planner.

A frame is challenging when the human's next 4 s deviate from the nominal
lane-following rollout from the same state (keep the current lane offset and
speed along the road) by ADE > 0.5 m. The phase places a frame of a scenario
roadblock before, during or after its event zone.
"""

from __future__ import annotations

import numpy as np

from clap.metrics import N_WAYPOINTS
from clap.sim.drive import Trace
from clap.sim.road import Road

CHALLENGE_ADE = 0.5  # metres


def nominal_deviation(road: Road, trace: Trace) -> np.ndarray:
    """(N,) ADE of the human future against the nominal rollout; NaN without 8 future frames."""
    n = len(trace.t)
    out = np.full(n, np.nan)
    steps = 0.5 * np.arange(1, N_WAYPOINTS + 1)
    for i in range(n - N_WAYPOINTS):
        s_nom = trace.s[i] + trace.speed[i] * steps
        x, y = road.point(s_nom, np.full(N_WAYPOINTS, trace.d[i]))
        human = trace.pose[i + 1:i + 1 + N_WAYPOINTS, :2]
        out[i] = float(np.mean(np.hypot(human[:, 0] - x, human[:, 1] - y)))
    return out


def phases(trace: Trace) -> list[str]:
    """'none' in ordinary roadblocks, else before / during / after the layout's event zone."""
    out = []
    for s, block in zip(trace.s, trace.roadblock):
        event = block.layout.event
        if event is None:
            out.append("none")
            continue
        local = s - block.start
        out.append("before" if local < event[0] else "during" if local <= event[1] else "after")
    return out
