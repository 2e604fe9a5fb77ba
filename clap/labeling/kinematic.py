"""The offline labeler: segments proposed from the route's own motion and its map context, no model involved.

A frame holds a decision when the route's next seconds leave the path a driver holding the current speed and yaw
rate would take (a constant turn rate and velocity rollout, CTRV): braking, a stop, a lane change or a sharper
turn than the road so far all do, a steady bend does not. The labeler sees the whole route, as Claude does, so a
frame before a stop is a decision frame too. Labels follow from how the path leaves the rollout: along the heading
(longitudinal), across it (lateral), and the map (a stop where the map has an intersection is a stop sign's).
It cannot see the scene, so every segment's uncertainty is "high" and its component is a guess from kinematics.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from clap.errors import ClapError
from clap.hashing import stable_hash
from clap.version import code_version
from clap.labeling.base import Budget, LabelOutcome
from clap.labeling.request import LabelingInstructions
from clap.labeling.routes import RouteInput
from clap.labeling.segments import Segment

FRAME_DT = 0.5  # s between NAVSIM frames (2 Hz)
HORIZON = 8  # frames ahead: the planner's 4 s


@dataclass(frozen=True, slots=True)
class KinematicSettings:
    deviation_m: float = 1.0  # mean distance from the CTRV rollout that makes a frame a decision frame
    min_future: int = 3  # frames ahead needed to judge a frame
    stop_speed: float = 1.0  # m/s: slower than this somewhere ahead is a stop
    merge_gap: int = 1  # decision runs this many frames apart become one segment
    min_frames: int = 2  # shorter runs are noise


def _rollout(x0: float, y0: float, heading: float, speed: float, yaw_rate: float, steps: np.ndarray) -> np.ndarray:
    """(len(steps), 2) positions of a constant turn rate and velocity rollout at ``steps`` seconds."""
    if abs(yaw_rate) < 1e-4:
        return np.stack([x0 + speed * steps * math.cos(heading), y0 + speed * steps * math.sin(heading)], axis=1)
    r = speed / yaw_rate
    h = heading + yaw_rate * steps
    return np.stack([x0 + r * (np.sin(h) - math.sin(heading)), y0 - r * (np.cos(h) - math.cos(heading))], axis=1)


@dataclass(frozen=True, slots=True)
class _FrameMotion:
    deviation: float  # mean distance from the rollout over the frames ahead, metres
    along: float  # mean signed shortfall along the heading (positive: behind the rollout, i.e. braking)
    across: float  # mean absolute offset across the heading
    min_speed_ahead: float
    turn_ahead_deg: float  # heading change over the frames ahead, beyond the rollout's


def frame_motion(route: RouteInput, settings: KinematicSettings) -> list[_FrameMotion | None]:
    xy = np.array([(f.x, f.y) for f in route.frames])
    speed = np.array([f.speed for f in route.frames])
    heading = np.unwrap(np.array([f.heading for f in route.frames]))
    n = len(route.frames)
    out: list[_FrameMotion | None] = []
    for i in range(n):
        ahead = min(HORIZON, n - 1 - i)
        if ahead < settings.min_future:
            out.append(None)
            continue
        yaw_rate = math.radians(route.frames[i].heading_change_deg) / FRAME_DT
        steps = FRAME_DT * np.arange(1, ahead + 1)
        diff = xy[i + 1:i + 1 + ahead] - _rollout(xy[i, 0], xy[i, 1], heading[i], speed[i], yaw_rate, steps)
        fwd = np.array([math.cos(heading[i]), math.sin(heading[i])])
        left = np.array([-fwd[1], fwd[0]])
        turn = math.degrees(heading[i + ahead] - heading[i] - yaw_rate * ahead * FRAME_DT)
        out.append(_FrameMotion(float(np.mean(np.hypot(diff[:, 0], diff[:, 1]))), float(np.mean(-diff @ fwd)),
                                float(np.mean(np.abs(diff @ left))), float(speed[i:i + 1 + ahead].min()), turn))
    return out


def _runs(flags: list[bool], merge_gap: int, min_frames: int) -> list[tuple[int, int]]:
    runs: list[list[int]] = []
    for i, on in enumerate(flags):
        if not on:
            continue
        if runs and i - runs[-1][1] <= merge_gap + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return [(a, b) for a, b in runs if b - a + 1 >= min_frames]


def _labels(motions: list[_FrameMotion], route: RouteInput, settings: KinematicSettings) -> tuple[str, str, str]:
    along = float(np.mean([m.along for m in motions]))
    across = float(np.mean([m.across for m in motions]))
    turn = float(np.mean([abs(m.turn_ahead_deg) for m in motions]))
    stops = min(m.min_speed_ahead for m in motions) < settings.stop_speed
    junction = route.map.intersection == "yes"
    if stops:
        longitudinal = "stop_static" if junction else "yield_agent"
    elif abs(along) > 0.5 * settings.deviation_m:
        longitudinal = "speed_adapt"
    else:
        longitudinal = "keep_speed"
    if turn > 20.0:
        lateral = "turn"
    elif across > 0.5 * settings.deviation_m:
        lateral = "nudge_out"
    else:
        lateral = "lane_keep"
    if stops:
        component = "yield_stop_high" if junction else "vru_crossing_high"
    elif lateral == "turn":
        component = "road_geometry_high"
    elif lateral == "nudge_out":
        component = "critical_obj_high"
    else:
        component = "none"
    return longitudinal, lateral, component


class KinematicLabeler:
    """SegmentLabeler without a model: the default when no API key is set."""

    name = "kinematic"

    def __init__(self, settings: KinematicSettings, instructions: LabelingInstructions) -> None:
        self.settings = settings
        self.instructions = instructions
        # the rule's version: its settings and its code, so an edit of the rule labels every route again
        self.model = "kinematic-ctrv-" + stable_hash(settings, code_version("clap.labeling.kinematic"), length=8)

    def request_key(self, route: RouteInput) -> str:
        # the taxonomy is in the key too: the labels must be its values, and a new taxonomy rebuilds every source
        return stable_hash(route.fingerprint(), self.model, self.instructions.hash, length=32)

    def segments(self, route: RouteInput) -> tuple[Segment, ...]:
        motion = frame_motion(route, self.settings)
        flags = [m is not None and m.deviation > self.settings.deviation_m for m in motion]
        allowed = {axis: set(self.instructions.taxonomy.allowed(axis)) for axis in ("longitudinal", "lateral", "component")}
        out = []
        for a, b in _runs(flags, self.settings.merge_gap, self.settings.min_frames):
            judged = [m for m in motion[a:b + 1] if m is not None]
            longitudinal, lateral, component = _labels(judged, route, self.settings)
            for axis, value in (("longitudinal", longitudinal), ("lateral", lateral), ("component", component)):
                if value not in allowed[axis]:
                    raise ClapError(f"the kinematic labeler's {axis} label {value!r} is not in the taxonomy "
                                    f"{self.instructions.taxonomy.digest[:12]}; add it to prompts/taxonomy.yaml")
            peak = max(m.deviation for m in judged)
            out.append(Segment(a, b, longitudinal, lateral, component, "high",
                               f"kinematic rule: the next {HORIZON * FRAME_DT:.0f} s leave a constant speed and "
                               f"yaw-rate rollout by up to {peak:.1f} m"))
        return tuple(out)

    def label(self, routes: Sequence[RouteInput], budget: Budget,
              on_outcome: Callable[[LabelOutcome], None] | None = None) -> list[LabelOutcome]:
        outcomes = []
        for route in routes:
            outcome = LabelOutcome(route.route_id, self.request_key(route), self.segments(route))
            outcomes.append(outcome)
            if on_outcome is not None:
                on_outcome(outcome)
        return outcomes
