"""Roadblock types: a fixed static layout each, and the human behaviour the ground truth follows.

All positions are in the roadblock's local arc length ``s`` (0 at its start) and
lateral offset ``d`` (ego lane centre 0, left lane +3.5). The layout of a
roadblock is drawn once from its own seed and never changes between
traversals; what varies per traversal lives in ``Dynamics``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from clap.sim.road import LANE_WIDTH, CurveSpec

SCENARIO_TYPES = ("construction", "stop_sign", "blocked_lane", "crosswalk", "sharp_curve", "slow_bus")
ROADBLOCK_LENGTH = 90.0  # metres: 13-18 frames at cruise speed, the paper's route unit

# BGR colours
ORANGE, RED, WHITE, YELLOW, GREY = (0, 120, 255), (30, 30, 200), (235, 235, 235), (0, 215, 255), (90, 90, 90)

FINE_LABELS = {
    "construction": "speed_adapt__nudge_out__odd_construction__low",
    "stop_sign": "stop_static__lane_keep__yield_stop_high__low",
    "blocked_lane": "speed_adapt__nudge_out__critical_obj_high__medium",
    "crosswalk": "yield_agent__lane_keep__vru_crossing_high__medium",
    "sharp_curve": "speed_adapt__turn__road_geometry_high__low",
    "slow_bus": "follow_lead__lane_keep__slow_lead_vehicle__low",
}


@dataclass(frozen=True, slots=True)
class Box:
    """A static 3D box on the ground, in roadblock-local road coordinates."""

    s: float
    d: float
    length: float
    width: float
    height: float
    colour: tuple[int, int, int]
    name: str  # NAVSIM gt_names category
    z: float = 0.0  # bottom height (a sign board on a pole)
    yaw: float = 0.0  # relative to the road direction


@dataclass(frozen=True, slots=True)
class Mark:
    """A flat quad painted on the road: s0..s1 along, d0..d1 across."""

    s0: float
    s1: float
    d0: float
    d1: float
    colour: tuple[int, int, int]
    paint: bool = True  # paint goes over the road surface; False: part of the surface (a crossing road)


@dataclass(frozen=True, slots=True)
class Detour:
    """Move to ``offset`` over [out0, out1], hold, come back over [back0, back1]."""

    out0: float
    out1: float
    back0: float
    back1: float
    offset: float = LANE_WIDTH

    def offset_at(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        up = np.clip((s - self.out0) / (self.out1 - self.out0), 0, 1)
        down = np.clip((s - self.back0) / (self.back1 - self.back0), 0, 1)
        ramp = lambda u: 0.5 - 0.5 * np.cos(np.pi * u)  # noqa: E731
        return self.offset * (ramp(up) - ramp(down))


@dataclass(frozen=True, slots=True)
class Layout:
    kind: str  # "ordinary" or one of SCENARIO_TYPES
    boxes: tuple[Box, ...] = ()
    marks: tuple[Mark, ...] = ()
    speed_zones: tuple[tuple[float, float, float], ...] = ()  # (s0, s1, max speed m/s)
    stop_at: float | None = None  # stop line (stop sign): full stop, then go
    crosswalk_at: float | None = None  # yield to the pedestrian crossing here
    bus: bool = False
    detour: Detour | None = None
    curve: CurveSpec | None = None
    event: tuple[float, float] | None = None  # local s range where the scene differs from cruising
    landmarks: tuple[Box, ...] = field(default=())

    @property
    def fine_label(self) -> str | None:
        return FINE_LABELS.get(self.kind)


def _landmarks(rng: np.random.Generator) -> tuple[Box, ...]:
    """Roadside buildings in a two-colour palette of this roadblock's own: its visual identity."""
    palette = rng.integers(30, 240, size=(2, 3))
    boxes = []
    n = int(rng.integers(8, 12))
    for k in range(n):
        side = -1 if k % 2 == 0 else 1
        d = -7.5 - rng.uniform(0, 4) if side < 0 else LANE_WIDTH + 7.5 + rng.uniform(0, 4)
        colour = tuple(int(c) for c in palette[k % 2])
        boxes.append(Box(s=float((k + rng.uniform(0.1, 0.9)) * ROADBLOCK_LENGTH / n), d=float(d),
                         length=float(rng.uniform(6, 12)), width=float(rng.uniform(5, 9)),
                         height=float(rng.uniform(6, 16)), colour=colour, name="generic_object"))
    return tuple(boxes)


def make_layout(kind: str, rng: np.random.Generator) -> Layout:
    """The fixed layout of one roadblock of ``kind``, drawn from the roadblock's own generator."""
    landmarks = _landmarks(rng)
    e = float(rng.uniform(50, 60))  # where the scene's key object sits
    if kind == "ordinary":
        curve = None
        if rng.random() < 0.5:  # gentle bends keep normal driving from being a straight line
            radius = float(rng.uniform(120, 300)) * (1 if rng.random() < 0.5 else -1)
            curve = CurveSpec(start=10.0, length=60.0, curvature=1.0 / radius)
        parked = tuple(
            Box(s=float(rng.uniform(10, 80)), d=-4.0, length=4.5, width=1.9, height=1.5,
                colour=tuple(int(c) for c in rng.integers(30, 220, 3)), name="vehicle")
            for _ in range(int(rng.integers(0, 3)))
        )
        return Layout("ordinary", boxes=parked, curve=curve, landmarks=landmarks)
    if kind == "construction":
        cones = tuple(Box(s=e + 3.0 * k, d=float(rng.uniform(-0.6, 0.6)), length=0.5, width=0.5, height=0.8,
                          colour=ORANGE, name="traffic_cone") for k in range(7))
        barrier = (Box(s=e - 2, d=0.0, length=0.4, width=2.6, height=1.0, colour=ORANGE, name="barrier"),)
        sign = (Box(s=e - 25, d=-2.6, length=0.1, width=1.0, height=1.0, z=1.0, colour=ORANGE, name="czone_sign"),)
        return Layout(kind, boxes=cones + barrier + sign, speed_zones=((e - 15, e + 25, 5.0),),
                      detour=Detour(e - 20, e - 4, e + 21, e + 34), event=(e - 35, e + 34), landmarks=landmarks)
    if kind == "stop_sign":
        sign = (Box(s=e, d=-2.6, length=0.1, width=0.9, height=0.9, z=1.6, colour=RED, name="czone_sign"),
                Box(s=e, d=-2.6, length=0.1, width=0.1, height=1.6, colour=GREY, name="generic_object"))
        marks = (Mark(e, e + 0.6, -1.75, 1.75, WHITE), Mark(e + 1, e + 12, -12, 15, (70, 70, 70), paint=False))
        return Layout(kind, boxes=sign, marks=marks, stop_at=e, event=(e - 30, e + 15), landmarks=landmarks)
    if kind == "blocked_lane":
        car = (Box(s=e, d=0.0, length=4.6, width=1.9, height=1.6, colour=tuple(int(c) for c in rng.integers(30, 220, 3)),
                   name="vehicle"),)
        return Layout(kind, boxes=car, speed_zones=((e - 12, e + 6, 7.0),),
                      detour=Detour(e - 22, e - 6, e + 6, e + 20), event=(e - 32, e + 20), landmarks=landmarks)
    if kind == "crosswalk":
        stripes = tuple(Mark(e, e + 3, -1.75 + 1.0 * k, -1.25 + 1.0 * k, WHITE) for k in range(7))
        return Layout(kind, marks=stripes, crosswalk_at=e, event=(e - 30, e + 10), landmarks=landmarks)
    if kind == "sharp_curve":
        radius = float(rng.uniform(22, 28)) * (1 if rng.random() < 0.5 else -1)
        length = abs(radius) * np.pi / 2
        start = 30.0
        side = -2.8 if radius > 0 else LANE_WIDTH + 2.8  # chevrons on the outside of the bend
        chevrons = tuple(Box(s=start + length * k / 4, d=side, length=0.1, width=0.8, height=0.6, z=0.8, colour=YELLOW,
                             name="czone_sign") for k in range(5))
        return Layout(kind, boxes=chevrons, curve=CurveSpec(start, float(length), 1.0 / radius),
                      speed_zones=((start, start + length, 5.5),), event=(start - 25, start + length + 5),
                      landmarks=landmarks)
    if kind == "slow_bus":
        return Layout(kind, bus=True, event=(10.0, ROADBLOCK_LENGTH), landmarks=landmarks)
    raise ValueError(f"unknown roadblock kind {kind!r}")


@dataclass(frozen=True, slots=True)
class Dynamics:
    """What changes from one traversal to the next."""

    cruise: float  # m/s
    stop_wait: float  # s at a stop line
    pedestrian_trigger: float  # ego distance to the crosswalk when the pedestrian steps out, m
    pedestrian_speed: float  # m/s
    bus_start: float  # bus position (local s) when the ego enters the roadblock
    lateral_bias: float  # m, the driver's offset from the lane centre
    brightness: float  # image brightness factor
    traffic: tuple[tuple[float, float], ...]  # left-lane vehicles: (start s ahead of the ego, speed)

    @classmethod
    def draw(cls, rng: np.random.Generator) -> "Dynamics":
        n_traffic = int(rng.integers(0, 3))
        return cls(
            cruise=float(rng.uniform(8.0, 12.0)),
            stop_wait=float(rng.uniform(1.5, 3.0)),
            pedestrian_trigger=float(rng.uniform(28.0, 40.0)),
            pedestrian_speed=float(rng.uniform(1.0, 1.6)),
            bus_start=float(rng.uniform(28.0, 40.0)),
            lateral_bias=float(rng.uniform(-0.15, 0.15)),
            brightness=float(rng.uniform(0.85, 1.1)),
            traffic=tuple((float(rng.uniform(-20, 60)), float(rng.uniform(8, 14))) for _ in range(n_traffic)),
        )
