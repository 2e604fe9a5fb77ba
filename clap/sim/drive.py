"""The human driver: traverse a run of roadblocks, following each scenario's behaviour.

Integrated at 10 Hz and recorded at NAVSIM's 2 Hz. Longitudinal control tracks
the lowest of: the cruise speed, speed limits ahead (braking comfortably in
advance), stop lines (full stop, wait, go), a yielded crosswalk, and the gap to
a slow lead bus. Lateral position follows the layout's detour profile.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clap.sim.road import LANE_WIDTH, Road
from clap.sim.scenarios import ROADBLOCK_LENGTH, Box, Dynamics, Layout

DT = 0.1
RECORD_EVERY = 5  # 0.5 s
COMFORT_BRAKE = 2.2  # m/s^2, anticipating a limit or a stop line
YIELD_BRAKE = 3.5  # m/s^2, for a pedestrian who steps out
EGO_FRONT = 4.0  # rear axle to front bumper, m
BUS_SPEED = 4.0
BUS_LENGTH = 12.0
# Left-lane traffic makes room for a detour (the human's detour does not look; the traffic does): from this far
# before a detour until it ends, a car not clearly ahead of the ego falls back to a gap behind it
DETOUR_WARNING_M = 30.0
YIELD_AHEAD_M = 6.0  # a car whose centre is further ahead than this is past the ego and faster than it
YIELD_GAP_M = 10.0  # the car's centre this far behind the ego's rear axle


@dataclass(frozen=True, slots=True)
class PlacedRoadblock:
    roadblock_id: str
    start: float  # arc length on its road
    layout: Layout

    @property
    def end(self) -> float:
        return self.start + ROADBLOCK_LENGTH


@dataclass(frozen=True, slots=True)
class Mover:
    """A moving object as one frame records it: where it is on the road, its box, the object it is for its whole
    life (``track``, unique in the log) and its rates along (``ds``) and across (``dd``) the road, m/s."""

    s: float
    d: float
    box: Box
    track: str
    ds: float = 0.0
    dd: float = 0.0


@dataclass(frozen=True)
class Trace:
    """One log's recorded frames (N at 2 Hz) and the moving objects seen in each."""

    t: np.ndarray  # (N,) seconds since the log start
    s: np.ndarray  # (N,) arc length
    d: np.ndarray  # (N,) lateral offset
    pose: np.ndarray  # (N, 3) global x, y, yaw
    speed: np.ndarray  # (N,)
    accel: np.ndarray  # (N,) longitudinal
    lat_accel: np.ndarray  # (N,)
    roadblock: list[PlacedRoadblock]  # the roadblock each frame is in
    movers: list[list[Mover]]  # per frame: the pedestrians, buses and traffic in sight


def _detour_offset(blocks: list[PlacedRoadblock], s: float) -> float:
    return float(sum(b.layout.detour.offset_at(s - b.start) for b in blocks if b.layout.detour is not None))


def simulate(road: Road, blocks: list[PlacedRoadblock], dyn: Dynamics) -> Trace:
    """Drive from the start of ``blocks[0]`` to the end of ``blocks[-1]`` (contiguous on ``road``)."""
    s = blocks[0].start + 1.0
    s_end = blocks[-1].end - 1.0
    v = dyn.cruise
    t = 0.0
    stop_done: dict[int, bool] = {}
    stop_wait: dict[int, float] = {}
    ped_d = {i: -3.5 for i, b in enumerate(blocks) if b.layout.crosswalk_at is not None}
    ped_walking = {i: False for i in ped_d}
    bus_s = {i: b.start + dyn.bus_start for i, b in enumerate(blocks) if b.layout.bus}
    traffic = [(blocks[0].start + off, speed, speed) for off, speed in dyn.traffic]  # s, cruise speed, speed now
    rec = {k: [] for k in ("t", "s", "v", "a", "movers")}
    step = 0
    a = 0.0
    while s < s_end and t < 600:
        v_ref = dyn.cruise
        stop_dist = np.inf  # distance to the nearest point the ego must stop at
        for i, b in enumerate(blocks):
            lay = b.layout
            for z0, z1, vmax in lay.speed_zones:
                g0, g1 = b.start + z0, b.start + z1
                if s < g1:
                    v_ref = min(v_ref, vmax if s >= g0 else np.sqrt(vmax**2 + 2 * COMFORT_BRAKE * (g0 - s)))
            if lay.stop_at is not None and not stop_done.get(i, False):
                stop_point = b.start + lay.stop_at - EGO_FRONT
                v_ref = min(v_ref, np.sqrt(2 * COMFORT_BRAKE * max(0.0, stop_point - s)))
                stop_dist = min(stop_dist, stop_point - s)
                if stop_point - s < 0.6 and v < 0.3:
                    stop_wait[i] = stop_wait.get(i, 0.0) + DT
                    if stop_wait[i] >= dyn.stop_wait:
                        stop_done[i] = True
            if i in ped_d:
                crossing = b.start + lay.crosswalk_at
                if not ped_walking[i] and crossing - s <= dyn.pedestrian_trigger:
                    ped_walking[i] = True
                if ped_walking[i] and ped_d[i] < LANE_WIDTH * 1.7 and s < crossing - EGO_FRONT - 0.5:
                    stop_point = crossing - EGO_FRONT - 1.5
                    v_ref = min(v_ref, np.sqrt(2 * YIELD_BRAKE * max(0.0, stop_point - s)))
                    stop_dist = min(stop_dist, stop_point - s)
            if i in bus_s and bus_s[i] < b.end + 10:
                gap = bus_s[i] - BUS_LENGTH / 2 - (s + EGO_FRONT)
                if gap > -5:
                    v_ref = min(v_ref, np.sqrt(max(0.0, BUS_SPEED**2 + 2 * COMFORT_BRAKE * (gap - 8.0))))
        if step % RECORD_EVERY == 0:
            movers = []
            for i, d_p in ped_d.items():
                if d_p < 9:
                    movers.append(Mover(blocks[i].start + blocks[i].layout.crosswalk_at + 1.5, d_p,
                                        Box(0, 0, 0.5, 0.6, 1.75, (60, 40, 160), "pedestrian"), f"pedestrian-{i}",
                                        dd=dyn.pedestrian_speed if ped_walking[i] else 0.0))
            for i, sb in bus_s.items():
                if sb < blocks[i].end + 10 and sb <= road.length:
                    movers.append(Mover(sb, 0.0, Box(0, 0, BUS_LENGTH, 2.5, 3.2, (0, 190, 250), "vehicle"), f"bus-{i}",
                                        ds=BUS_SPEED if s >= blocks[i].start - 5 else 0.0))
            for k, (st, _, v_car) in enumerate(traffic):
                # off either end of the road a car is off the map (Road.point would pin it to the end)
                if s - 30 < st < s + 80 and 0.0 <= st <= road.length:
                    movers.append(Mover(st, LANE_WIDTH, Box(0, 0, 4.5, 1.9, 1.5, (150, 90, 40), "vehicle"),
                                        f"traffic-{k}", ds=v_car))
            rec["t"].append(t), rec["s"].append(s), rec["v"].append(v), rec["a"].append(a), rec["movers"].append(movers)
        a = float(np.clip((v_ref - v) / 0.7, -5.0, 1.5))
        if stop_dist < np.inf and v > 0:
            # the speed-tracking lag would overshoot a stop line: brake at the rate that stops on it
            a = min(a, -v * v / (2 * max(stop_dist, 0.05))) if stop_dist < v * v / (2 * COMFORT_BRAKE) + 1 else a
        v = max(0.0, v + a * DT)
        s += v * DT
        t += DT
        step += 1
        for i in ped_d:
            if ped_walking[i]:
                ped_d[i] += dyn.pedestrian_speed * DT
        for i, b in enumerate(blocks):
            if i in bus_s and s >= b.start - 5:  # the bus pulls out as the ego arrives
                bus_s[i] += BUS_SPEED * DT
        detour_near = any(b.layout.detour is not None
                          and b.start + b.layout.detour.out0 - DETOUR_WARNING_M <= s <= b.start + b.layout.detour.back1
                          for b in blocks)
        moved = []
        for st, sp, _ in traffic:
            v_car = sp
            if detour_near and st < s + YIELD_AHEAD_M:
                v_car = float(np.clip(v + 0.5 * ((s - YIELD_GAP_M) - st), 0.0, sp))
            moved.append((st + v_car * DT, sp, v_car))
        traffic = moved

    s_arr = np.array(rec["s"])
    d_arr = np.array([_detour_offset(blocks, x) for x in s_arr]) + dyn.lateral_bias
    dd = np.array([(_detour_offset(blocks, x + 0.5) - _detour_offset(blocks, x - 0.5)) for x in s_arr])
    x, y, yaw = road.pose(s_arr, d_arr, dd)
    speed = np.array(rec["v"])
    kappa = np.interp(s_arr, road.s, road.curvature)
    which = [next(b for b in blocks if b.start <= x_ < b.end + 1e-6) for x_ in np.minimum(s_arr, blocks[-1].end - 1e-6)]
    return Trace(
        t=np.array(rec["t"]), s=s_arr, d=d_arr, pose=np.column_stack([x, y, yaw]), speed=speed,
        accel=np.array(rec["a"]), lat_accel=speed**2 * kappa, roadblock=which, movers=rec["movers"],
    )
