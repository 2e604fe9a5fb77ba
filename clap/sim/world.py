"""Generate a synthetic world as NAVSIM-format files.

A world directory holds navsim_logs/<split>/*.pkl, sensor_blobs/<split>/...,
maps/roadblocks.geojson and oracle/labels.parquet. Everything is a function of
(preset, seed): the same pair writes byte-identical files, whatever the number
of worker processes, because every log draws from its own seeded generator.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from clap.errors import ClapError
from clap.navsim import CAMERAS
from clap.navsim.writer import atomic_write_bytes, camera_calibration, make_frame, token_for, write_log
from clap.progress import progress
from clap.sim.drive import PlacedRoadblock, Trace, simulate
from clap.sim.oracle import CHALLENGE_ADE, nominal_deviation, phases
from clap.sim.presets import WorldPreset
from clap.sim.render import box_quads, render, rig
from clap.sim.road import LANE_WIDTH, LEFT_EDGE, RIGHT_EDGE, Road
from clap.sim.scenarios import ROADBLOCK_LENGTH, SCENARIO_TYPES, Box, Dynamics, Layout, make_layout

RENDERED = ("CAM_F0", "CAM_L0", "CAM_R0", "CAM_B0")  # the planner's cameras; the other four get a plain image
SPLITS = ("pretrain", "trainval", "test")
ASPHALT, LINE, SKY, GRASS = (72, 72, 72), (225, 225, 225), (235, 200, 150), (70, 125, 80)
T0_US = 1_900_000_000_000_000
# map context written into the geofence (docs/world.md): every road is the same two-lane surface (clap/sim/road.py:
# the ego lane and the left lane between RIGHT_EDGE and LEFT_EDGE), and each scene name has one road type
LANE_COUNT = round((LEFT_EDGE - RIGHT_EDGE) / LANE_WIDTH)
ROAD_TYPES = {"main": "arterial", "suburb": "residential"}


@dataclass(frozen=True)
class RoadScene:
    """A road and everything static on it, as quads ready to render."""

    name: str
    road: Road
    blocks: list[PlacedRoadblock]
    ground_s: np.ndarray  # (G,) arc length of each road-surface quad (for culling)
    ground: np.ndarray  # (G, 4, 3)
    ground_colour: np.ndarray  # (G, 3)
    paint_s: np.ndarray  # lane lines and marks, drawn over the surface
    paint: np.ndarray
    paint_colour: np.ndarray
    solid_s: np.ndarray
    solid: np.ndarray
    solid_colour: np.ndarray
    static_boxes: list[tuple[float, float, Box]]  # (s, d, box) for annotations


@dataclass(frozen=True, slots=True)
class LogPlan:
    split: str
    index: int
    road: str
    first: int  # first and last roadblock index on the road (inclusive)
    last: int

    @property
    def log_name(self) -> str:
        return f"2030.01.01.00.00.00_sim-{self.split}_{self.index:04d}"


def _quad(road: Road, s0: float, s1: float, d0: float, d1: float) -> np.ndarray:
    xs, ys = road.point(np.array([s0, s1, s1, s0]), np.array([d0, d0, d1, d1]))
    return np.column_stack([xs, ys, np.zeros(4)])


def _road_scene(name: str, road: Road, blocks: list[PlacedRoadblock]) -> RoadScene:
    g_s, g_q, g_c = [], [], []  # road surface
    p_s, p_q, p_c = [], [], []  # paint
    for s0 in np.arange(0.0, road.length - 4.0, 4.0):
        s1 = s0 + 4.0
        g_s.append(s0)
        g_q.append(_quad(road, s0, s1, RIGHT_EDGE - 0.6, LEFT_EDGE + 0.6))
        g_c.append(ASPHALT)
        p_s += [s0] * 2
        p_q += [_quad(road, s0, s1, RIGHT_EDGE - 0.08, RIGHT_EDGE + 0.08),
                _quad(road, s0, s1, LEFT_EDGE - 0.08, LEFT_EDGE + 0.08)]
        p_c += [LINE, LINE]
        if int(s0 / 4.0) % 2 == 0:  # dashed line between the two lanes
            p_s.append(s0)
            p_q.append(_quad(road, s0, s1 - 1.0, 1.67, 1.83))
            p_c.append(LINE)
    s_s, s_q, s_c, static = [], [], [], []
    for b in blocks:
        for m in b.layout.marks:
            target = (p_s, p_q, p_c) if m.paint else (g_s, g_q, g_c)
            target[0].append(b.start + m.s0)
            target[1].append(_quad(road, b.start + m.s0, b.start + m.s1, m.d0, m.d1))
            target[2].append(m.colour)
        for box in b.layout.boxes + b.layout.landmarks:
            s = b.start + box.s
            x, y = road.point(s, box.d)
            _, _, h = road.frame_at(s)
            quads = box_quads(float(x), float(y), float(h) + box.yaw, box.length, box.width, box.height, box.z)
            s_s += [s] * len(quads)
            s_q.append(quads)
            s_c += [box.colour] * len(quads)
            static.append((s, box.d, box))
    return RoadScene(name, road, blocks, np.array(g_s), np.array(g_q), np.array(g_c, dtype=np.float64),
                     np.array(p_s), np.array(p_q), np.array(p_c, dtype=np.float64),
                     np.array(s_s), np.concatenate(s_q), np.array(s_c, dtype=np.float64), static)


def build_world(preset: WorldPreset, seed: int) -> dict[str, RoadScene]:
    """The main road (scenario roadblocks, each between ordinary ones) and the suburb road."""
    kinds = ["ordinary"]
    for _ in range(preset.scenario_roadblocks_per_type):
        for kind in SCENARIO_TYPES:
            kinds += [kind, "ordinary"]
    roads = {}
    for name, road_kinds, origin in (("main", kinds, (0.0, 0.0, 0.3)),
                                     ("suburb", ["ordinary"] * preset.suburb_roadblocks, (0.0, 20000.0, -0.4))):
        blocks, curves = [], []
        for i, kind in enumerate(road_kinds):
            layout = make_layout(kind, np.random.default_rng([seed, 1, len(roads), i]))
            blocks.append(PlacedRoadblock(f"{name}-{i:03d}-{kind}", i * ROADBLOCK_LENGTH, layout))
            if layout.curve is not None:
                curves.append((i * ROADBLOCK_LENGTH, layout.curve))
        road = Road.build(origin, len(road_kinds) * ROADBLOCK_LENGTH, curves)
        roads[name] = _road_scene(name, road, blocks)
    return roads


def plan_logs(preset: WorldPreset, seed: int, world: dict[str, RoadScene]) -> list[LogPlan]:
    rng = np.random.default_rng([seed, 2])
    plans: list[LogPlan] = []
    main = world["main"].blocks
    scenario_idx = [i for i, b in enumerate(main) if b.layout.kind != "ordinary"]
    lo, hi = preset.pretrain_log_roadblocks
    n_suburb = len(world["suburb"].blocks)
    for k in range(preset.pretrain_logs):
        span = int(rng.integers(lo, hi + 1))
        first = int(rng.integers(0, max(1, n_suburb - span + 1)))
        plans.append(LogPlan("pretrain", k, "suburb", first, min(n_suburb - 1, first + span - 1)))
    for split, count, k in (("pretrain", preset.pretrain_traversals, preset.pretrain_logs),
                            ("trainval", preset.trainval_traversals, 0), ("test", preset.test_traversals, 0)):
        for i in scenario_idx:
            for _ in range(count):
                plans.append(LogPlan(split, k, "main", i - 1, min(len(main) - 1, i + 1)))
                k += 1
    return plans


_WORLD_CACHE: dict = {}


def _world(preset: WorldPreset, seed: int) -> dict[str, RoadScene]:
    key = (preset, seed)
    if key not in _WORLD_CACHE:
        _WORLD_CACHE.clear()
        _WORLD_CACHE[key] = build_world(preset, seed)
    return _WORLD_CACHE[key]


def _movers_quads(scene: RoadScene, movers) -> tuple[np.ndarray, np.ndarray]:
    quads, colours = [], []
    for s, d, box in movers:
        x, y = scene.road.point(s, d)
        _, _, h = scene.road.frame_at(s)
        q = box_quads(float(x), float(y), float(h), box.length, box.width, box.height)
        quads.append(q)
        colours += [box.colour] * len(q)
    if not quads:
        return np.zeros((0, 4, 3)), np.zeros((0, 3))
    return np.concatenate(quads), np.array(colours, dtype=np.float64)


def _annotations(scene: RoadScene, pose: np.ndarray, s_ego: float, movers) -> dict:
    boxes, names, vels = [], [], []
    c, s = np.cos(pose[2]), np.sin(pose[2])
    for s_obj, d, box in list(scene.static_boxes) + list(movers):
        if abs(s_obj - s_ego) > 60:
            continue
        x, y = scene.road.point(s_obj, d)
        _, _, h = scene.road.frame_at(s_obj)
        dx, dy = float(x) - pose[0], float(y) - pose[1]
        boxes.append([c * dx + s * dy, -s * dx + c * dy, box.z + box.height / 2, box.length, box.width, box.height,
                      float(np.arctan2(np.sin(h + box.yaw - pose[2]), np.cos(h + box.yaw - pose[2])))])
        names.append(box.name)
        vels.append([0.0, 0.0, 0.0])
    n = len(boxes)
    return {"gt_boxes": np.array(boxes, dtype=np.float64).reshape(n, 7), "gt_names": np.array(names, dtype="<U16"),
            "gt_velocity_3d": np.array(vels, dtype=np.float64).reshape(n, 3),
            "instance_tokens": [token_for("obj", k) for k in range(n)], "track_tokens": [token_for("trk", k) for k in range(n)]}


def _plain_jpeg(width: int, height: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.full((height, width, 3), 110, np.uint8))
    assert ok
    return buf.tobytes()


def _command(road: Road, s: float) -> int:
    turn = road.heading_change_ahead(s, 20.0)
    return 0 if turn > 0.35 else 2 if turn < -0.35 else 1


def _trace(preset: WorldPreset, seed: int, plan: LogPlan) -> tuple[RoadScene, list[PlacedRoadblock], Dynamics, Trace]:
    scene = _world(preset, seed)[plan.road]
    blocks = scene.blocks[plan.first:plan.last + 1]
    dyn = Dynamics.draw(np.random.default_rng([seed, 3, SPLITS.index(plan.split), plan.index]))
    return scene, blocks, dyn, simulate(scene.road, blocks, dyn)


def oracle_rows(preset: WorldPreset, seed: int, plan: LogPlan, trace: Trace | None = None) -> list[dict]:
    """The oracle labels of one log (simulation only, no rendering)."""
    scene = _world(preset, seed)[plan.road]
    if trace is None:
        trace = _trace(preset, seed, plan)[3]
    deviation = nominal_deviation(scene.road, trace)
    phase = phases(trace)
    rows = []
    for i in range(len(trace.t)):
        block = trace.roadblock[i]
        challenging = bool(deviation[i] > CHALLENGE_ADE) if np.isfinite(deviation[i]) else False
        rows.append({
            "token": token_for(seed, plan.split, plan.index, i), "split": plan.split, "roadblock_id": block.roadblock_id,
            "scenario": block.layout.kind, "phase": phase[i], "is_challenging": challenging,
            "fine_label": block.layout.fine_label if challenging and block.layout.fine_label else None,
            "nominal_ade": float(deviation[i]) if np.isfinite(deviation[i]) else None,
        })
    return rows


def generate_log(preset: WorldPreset, seed: int, plan: LogPlan, out: str) -> list[dict]:
    """Simulate, render and write one log; return its oracle rows."""
    scene, blocks, dyn, trace = _trace(preset, seed, plan)
    root = Path(out)
    calib = {cam: camera_calibration(cam, preset.width, preset.height) for cam in CAMERAS}
    cams = {c.name: c for c in rig(CAMERAS, preset.width, preset.height) if c.name in RENDERED}
    plain = _plain_jpeg(preset.width, preset.height)
    route = [b.roadblock_id for b in blocks]
    n = len(trace.t)
    tokens = [token_for(seed, plan.split, plan.index, i) for i in range(n)]
    sky = tuple(int(min(255, c * dyn.brightness)) for c in SKY)
    base = root / "sensor_blobs" / plan.split
    frames = []
    for i in range(n):
        s_ego = float(trace.s[i])
        sel_g = (scene.ground_s > s_ego - 24) & (scene.ground_s < s_ego + 100)
        sel_p = (scene.paint_s > s_ego - 24) & (scene.paint_s < s_ego + 100)
        sel_s = (scene.solid_s > s_ego - 40) & (scene.solid_s < s_ego + 130)
        mq, mc = _movers_quads(scene, trace.movers[i])
        solids = (np.concatenate([scene.solid[sel_s], mq]), np.concatenate([scene.solid_colour[sel_s], mc]))
        ground = (scene.ground[sel_g], scene.ground_colour[sel_g])
        paint = (scene.paint[sel_p], scene.paint_colour[sel_p])
        frame = make_frame(
            token=tokens[i], log_name=plan.log_name, scene_token=token_for(seed, plan.split, plan.index, "scene", i // 40),
            frame_idx=i % 40, timestamp_us=T0_US + plan.index * 10**9 + int(round(trace.t[i] * 1e6)),
            pose=trace.pose[i], velocity=(float(trace.speed[i]), 0.0),
            acceleration=(float(trace.accel[i]), float(trace.lat_accel[i])), command=_command(scene.road, s_ego),
            roadblock_ids=route, map_location="sim-" + plan.road,
            sample_prev=tokens[i - 1] if i > 0 else None, sample_next=tokens[i + 1] if i + 1 < n else None,
            calibration=calib, anns=_annotations(scene, trace.pose[i], s_ego, trace.movers[i]),
        )
        frames.append(frame)
        for cam in CAMERAS:
            target = base / frame["cams"][cam]["data_path"]
            if cam in RENDERED:
                img = render(cams[cam], trace.pose[i], ground, solids, sky, GRASS, dyn.brightness, paint)
                ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 92])
                data = buf.tobytes()
            else:
                data = plain
            atomic_write_bytes(target, data)
    write_log(root, plan.split, plan.log_name, frames)
    return oracle_rows(preset, seed, plan, trace)


ORACLE_SCHEMA = pa.schema([
    ("token", pa.string()), ("split", pa.string()), ("roadblock_id", pa.string()), ("scenario", pa.string()),
    ("phase", pa.string()), ("is_challenging", pa.bool_()), ("fine_label", pa.string()), ("nominal_ade", pa.float64()),
])


@dataclass(frozen=True, slots=True)
class WorldSummary:
    root: Path
    preset: str
    seed: int
    frames: dict[str, int]  # split -> frames
    challenging_share: dict[str, float]  # scenario type -> share of pretrain frames that are challenging of it


def _is_intersection(layout: Layout) -> bool:
    """The map's ``intersection`` flag: the layout has a crossing road or a pedestrian crossing.

    Read from what the layouts draw (clap/sim/scenarios.py), not from the kind's name: stop_sign lays a crossing road
    across the roadblock (its road-surface ``Mark`` with ``paint=False``, d -12..+15 m), and crosswalk paints zebra
    stripes the ego yields at (``crosswalk_at``). A pedestrian crossing has no crossing road, but it counts as a
    junction here: traffic crosses the ego's path there. No other layout has either (ordinary, construction,
    blocked_lane, sharp_curve and slow_bus draw only lane paint, boxes and curves).
    """
    return layout.crosswalk_at is not None or any(not m.paint for m in layout.marks)


def _geofence(world: dict[str, RoadScene]) -> dict:
    features = []
    for scene in world.values():
        for b in scene.blocks:
            ring = scene.road.corridor(b.start, b.end)
            properties = {"roadblock_id": b.roadblock_id, "kind": b.layout.kind, "road": scene.name,
                          "intersection": _is_intersection(b.layout), "lane_count": LANE_COUNT,
                          "road_type": ROAD_TYPES[scene.name]}
            features.append({"type": "Feature", "properties": properties,
                             "geometry": {"type": "Polygon", "coordinates": [ring]}})
    return {"type": "FeatureCollection", "features": features}


def generate_world(preset: WorldPreset, seed: int, out: str | Path, workers: int | None = None,
                   show_progress: bool | None = None) -> WorldSummary:
    root = Path(out).resolve()
    if (root / "navsim_logs").exists() and any((root / "navsim_logs").iterdir()):
        raise ClapError(f"{root} already holds a world; choose an empty folder")
    world = _world(preset, seed)
    plans = plan_logs(preset, seed, world)
    workers = workers or min(2, os.cpu_count() or 1)
    rows: list[dict] = []
    with progress(f"world {preset.name}", len(plans), show_progress) as advance:
        if workers == 1:
            for plan in plans:
                rows += generate_log(preset, seed, plan, str(root))
                advance()
        else:
            with ProcessPoolExecutor(workers) as pool:
                for result in pool.map(generate_log, [preset] * len(plans), [seed] * len(plans), plans,
                                       [str(root)] * len(plans)):
                    rows += result
                    advance()
    atomic_write_bytes(root / "maps" / "roadblocks.geojson", json.dumps(_geofence(world), indent=0).encode())
    table = pa.Table.from_pylist(rows, schema=ORACLE_SCHEMA)
    (root / "oracle").mkdir(parents=True, exist_ok=True)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    atomic_write_bytes(root / "oracle" / "labels.parquet", sink.getvalue().to_pybytes())
    frames = {split: sum(r["split"] == split for r in rows) for split in SPLITS}
    pre = [r for r in rows if r["split"] == "pretrain"]
    share = {k: sum(r["is_challenging"] and r["scenario"] == k for r in pre) / max(1, len(pre)) for k in SCENARIO_TYPES}
    return WorldSummary(root, preset.name, seed, frames, share)
