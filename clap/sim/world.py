"""Generate a synthetic world as NAVSIM-format files.

A world directory holds navsim_logs/<split>/*.pkl, sensor_blobs/<split>/... (camera
images and merged lidar sweeps; rain and dusk images beside the images when asked,
clap/sim/atmosphere.py), maps/roadblocks.geojson and oracle/labels.parquet.
Everything is a function of (preset, seed): the same pair writes byte-identical
files, whatever the number of worker processes, because every log draws from its
own seeded generator.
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

from clap.errors import ClapError, InputFormatError
from clap.navsim import CAMERAS
from clap.navsim.reader import load_log_pickle
from clap.navsim.writer import atomic_write_bytes, camera_calibration, make_frame, token_for, write_log
from clap.paths import under_root
from clap.progress import progress
from clap.sim import weather_marker
from clap.sim.atmosphere import CONDITIONS, lamp_faces, look
from clap.sim.drive import PlacedRoadblock, Trace, simulate
from clap.sim.lidar import pcd_bytes, scan
from clap.sim.oracle import CHALLENGE_ADE, nominal_deviation, phases
from clap.sim.presets import WorldPreset
from clap.sim.render import Camera, box_quads, render, rig
from clap.sim.road import LANE_WIDTH, LEFT_EDGE, RIGHT_EDGE, Road
from clap.sim.scenarios import ROADBLOCK_LENGTH, SCENARIO_TYPES, Box, Dynamics, Layout, make_layout
from clap.version import code_version

RENDERED = ("CAM_F0", "CAM_L0", "CAM_R0", "CAM_B0")  # the planner's cameras; the other four get a plain image
SPLITS = ("pretrain", "trainval", "test")
WEATHER_SPLITS = ("trainval", "test")  # pretraining stays on the clear day; evaluation may shift the weather
ASPHALT, LINE, SKY, GRASS = (72, 72, 72), (225, 225, 225), (235, 200, 150), (70, 125, 80)
T0_US = 1_900_000_000_000_000
# map context written into the geofence (docs/world.md): every road is the same two-lane surface (clap/sim/road.py:
# the ego lane and the left lane between RIGHT_EDGE and LEFT_EDGE), and each scene name has one road type
LANE_COUNT = round((LEFT_EDGE - RIGHT_EDGE) / LANE_WIDTH)
ROAD_SHOULDER_M = 0.6  # the paved strip beyond each edge line: drawn as road surface, and drivable
# how far the drivable area runs on past each end of a road: the map ends there, the road does not
ROAD_RUN_ON_M = 15.0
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
        g_q.append(_quad(road, s0, s1, RIGHT_EDGE - ROAD_SHOULDER_M, LEFT_EDGE + ROAD_SHOULDER_M))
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
        for kind in preset.scenario_types or SCENARIO_TYPES:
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


def weather_code() -> str:
    """The code version the weather images depend on: everything that draws a frame (this module's closure)."""
    return code_version("clap.sim.world")


def _world(preset: WorldPreset, seed: int) -> dict[str, RoadScene]:
    key = (preset, seed)
    if key not in _WORLD_CACHE:
        _WORLD_CACHE.clear()
        _WORLD_CACHE[key] = build_world(preset, seed)
    return _WORLD_CACHE[key]


def _movers_quads(scene: RoadScene, movers, lamps: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Box faces of the frame's moving objects: (M, 4, 3) quads, (M, 3) colours and (M,) lamp kinds; with
    ``lamps`` the vehicles' front and rear faces are tiled with their lamps (atmosphere.lamp_faces)."""
    quads, colours, kinds = [], [], []
    for m in movers:
        x, y = scene.road.point(m.s, m.d)
        _, _, h = scene.road.frame_at(m.s)
        q = box_quads(float(x), float(y), float(h), m.box.length, m.box.width, m.box.height)
        if lamps and m.box.name == "vehicle":
            q, c, k = lamp_faces(q, m.box.colour)
        else:
            c, k = np.array([m.box.colour] * len(q), np.float64), np.zeros(len(q), np.int8)
        quads.append(q), colours.append(c), kinds.append(k)
    if not quads:
        return np.zeros((0, 4, 3)), np.zeros((0, 3)), np.zeros(0, np.int8)
    return np.concatenate(quads), np.concatenate(colours), np.concatenate(kinds)


@dataclass(frozen=True)
class FrameGeometry:
    """What one frame's cameras draw, culled around the ego, in world coordinates; weather never changes it."""

    ground: tuple[np.ndarray, np.ndarray]  # (G, 4, 3) road-surface quads, (G, 3) BGR
    paint: tuple[np.ndarray, np.ndarray]
    static: tuple[np.ndarray, np.ndarray]  # box faces of the roadblocks' layouts
    movers: list  # the frame's pedestrians, buses and traffic (clap.sim.drive.Mover)


def _geometry(scene: RoadScene, s_ego: float, movers) -> FrameGeometry:
    sel_g = (scene.ground_s > s_ego - 24) & (scene.ground_s < s_ego + 100)
    sel_p = (scene.paint_s > s_ego - 24) & (scene.paint_s < s_ego + 100)
    sel_s = (scene.solid_s > s_ego - 40) & (scene.solid_s < s_ego + 130)
    return FrameGeometry((scene.ground[sel_g], scene.ground_colour[sel_g]),
                         (scene.paint[sel_p], scene.paint_colour[sel_p]),
                         (scene.solid[sel_s], scene.solid_colour[sel_s]), movers)


def _sweep(scene: RoadScene, pose: np.ndarray, movers) -> bytes:
    """The frame's lidar file; the sweep culls by distance itself, so it gets the whole road (60 m of arc length
    is less than 60 m of range in a bend)."""
    mq, mc, _ = _movers_quads(scene, movers)
    solids = (np.concatenate([scene.solid, mq]), np.concatenate([scene.solid_colour, mc]))
    return pcd_bytes(scan(pose, (scene.ground, scene.ground_colour), (scene.paint, scene.paint_colour), solids, GRASS))


def weather_path(data_path: str, condition: str) -> str:
    """``<log>/CAM_F0/<token>.jpg`` -> ``<log>/CAM_F0/<token>_<condition>.jpg``: a condition's image beside the
    recorded one (the name clap.planner.data's ImageView reads)."""
    stem, dot, ext = data_path.rpartition(".")
    return f"{stem}_{condition}{dot}{ext}"


def _weather_rng(seed: int, token: str, condition: str, cam: str) -> np.random.Generator:
    """The rain, lens drops and sensor noise of one image: a function of the world seed, frame, condition, camera."""
    return np.random.default_rng([seed, 7, CONDITIONS.index(condition), CAMERAS.index(cam),
                                  int(token[:8], 16), int(token[8:], 16)])


def _jpeg(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 92])
    assert ok
    return buf.tobytes()


def _camera_images(scene: RoadScene, cams: dict[str, Camera], pose: np.ndarray, geo: FrameGeometry, sky,
                   brightness: float, condition: str, seed: int, token: str,
                   wanted: tuple[str, ...] = RENDERED) -> dict[str, bytes]:
    """JPEG bytes of the rendered cameras in ``wanted`` under ``condition`` ("clear": the recorded day)."""
    lit = condition != "clear"
    mq, mc, mk = _movers_quads(scene, geo.movers, lamps=lit)
    solids = (np.concatenate([geo.static[0], mq]), np.concatenate([geo.static[1], mc]))
    out = {}
    for cam in wanted:
        if not lit:
            img = render(cams[cam], pose, geo.ground, solids, sky, GRASS, brightness, geo.paint)
        else:
            lamps = np.concatenate([np.zeros(len(geo.static[0]), np.int8), mk])
            img = render(cams[cam], pose, geo.ground, solids, sky, GRASS, brightness, geo.paint,
                         look=look(condition), lamps=lamps, rng=_weather_rng(seed, token, condition, cam))
        out[cam] = _jpeg(img)
    return out


def _annotations(scene: RoadScene, pose: np.ndarray, s_ego: float, movers, frame_token: str, log_key: tuple) -> dict:
    """The frame's boxes as a NAVSIM log carries them: in the ego frame, each object's velocity (global, turned into
    the ego frame), one track token per object for its whole life in the log and one instance token per box."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    seen = [(k_s, d, box, f"static-{k}", 0.0, 0.0) for k, (k_s, d, box) in enumerate(scene.static_boxes)]
    seen += [(m.s, m.d, m.box, m.track, m.ds, m.dd) for m in movers]
    boxes, names, vels, tracks = [], [], [], []
    for s_obj, d, box, track, ds, dd in seen:
        if abs(s_obj - s_ego) > 60:
            continue
        x, y = scene.road.point(s_obj, d)
        _, _, h = scene.road.frame_at(s_obj)
        dx, dy = float(x) - pose[0], float(y) - pose[1]
        boxes.append([c * dx + s * dy, -s * dx + c * dy, box.z + box.height / 2, box.length, box.width, box.height,
                      float(np.arctan2(np.sin(h + box.yaw - pose[2]), np.cos(h + box.yaw - pose[2])))])
        # along the road's tangent and its left normal, as Road.point offsets d
        vx, vy = ds * np.cos(h) - dd * np.sin(h), ds * np.sin(h) + dd * np.cos(h)
        vels.append([c * vx + s * vy, -s * vx + c * vy, 0.0])
        names.append(box.name)
        tracks.append(track)
    n = len(boxes)
    return {"gt_boxes": np.array(boxes, dtype=np.float64).reshape(n, 7), "gt_names": np.array(names, dtype="<U16"),
            "gt_velocity_3d": np.array(vels, dtype=np.float64).reshape(n, 3),
            "instance_tokens": [token_for(frame_token, "box", t) for t in tracks],
            "track_tokens": [token_for(*log_key, "track", t) for t in tracks]}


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


def check_conditions(conditions) -> tuple[str, ...]:
    """The weather conditions asked for, each one the world can draw."""
    conditions = tuple(conditions)
    unknown = [c for c in conditions if c not in CONDITIONS]
    if unknown:
        raise ClapError(f"unknown weather condition {unknown[0]!r}; expected some of {', '.join(CONDITIONS)}")
    return conditions


def generate_log(preset: WorldPreset, seed: int, plan: LogPlan, out: str,
                 conditions: tuple[str, ...] = ()) -> list[dict]:
    """Simulate, render and write one log (images, lidar sweeps, the pickle), and the images of each weather
    condition in ``conditions``; return its oracle rows."""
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
        geo = _geometry(scene, s_ego, trace.movers[i])
        frame = make_frame(
            token=tokens[i], log_name=plan.log_name, scene_token=token_for(seed, plan.split, plan.index, "scene", i // 40),
            frame_idx=i % 40, timestamp_us=T0_US + plan.index * 10**9 + int(round(trace.t[i] * 1e6)),
            pose=trace.pose[i], velocity=(float(trace.speed[i]), 0.0),
            acceleration=(float(trace.accel[i]), float(trace.lat_accel[i])), command=_command(scene.road, s_ego),
            roadblock_ids=route, map_location="sim-" + plan.road,
            sample_prev=tokens[i - 1] if i > 0 else None, sample_next=tokens[i + 1] if i + 1 < n else None,
            calibration=calib,
            anns=_annotations(scene, trace.pose[i], s_ego, trace.movers[i], tokens[i], (seed, plan.split, plan.index)),
        )
        frames.append(frame)
        for condition in ("clear", *conditions):
            images = _camera_images(scene, cams, trace.pose[i], geo, sky, dyn.brightness, condition, seed, tokens[i])
            for cam in CAMERAS:
                path = frame["cams"][cam]["data_path"]
                target = base / (path if condition == "clear" else weather_path(path, condition))
                atomic_write_bytes(target, images.get(cam, plain))
        atomic_write_bytes(base / frame["lidar_path"], _sweep(scene, trace.pose[i], trace.movers[i]))
    write_log(root, plan.split, plan.log_name, frames)
    return oracle_rows(preset, seed, plan, trace)


def render_log_weather(preset: WorldPreset, seed: int, plan: LogPlan, out: str, conditions: tuple[str, ...],
                       overwrite: tuple[str, ...] = ()) -> int:
    """Render ``conditions`` for one log of an existing world, beside its images; returns the files written.

    The log is simulated again from (preset, seed), so its frames must be the ones the pickle holds: every token
    and pose is checked, and a world that another seed, preset or world code wrote is refused, never drawn over.
    An image already on disk is kept (writes are atomic: a file there is whole) unless its condition is in
    ``overwrite`` (the caller does not know that the current code drew it).
    """
    scene, _, dyn, trace = _trace(preset, seed, plan)
    root = Path(out)
    pkl = root / "navsim_logs" / plan.split / f"{plan.log_name}.pkl"
    try:  # a user's folder: its pickle may hold only containers and numpy arrays, as ingestion reads it
        recorded = load_log_pickle(pkl)
    except FileNotFoundError:
        raise ClapError(f"{pkl} does not exist: the world under {root} is not the {preset.name} world of seed {seed}"
                        " its world.json names") from None
    except InputFormatError as exc:
        raise InputFormatError(f"{pkl}: {exc}") from None
    tokens = [token_for(seed, plan.split, plan.index, i) for i in range(len(trace.t))]
    poses = np.array([f["ego2global_translation"][:2] for f in recorded]).reshape(-1, 2)
    if [f["token"] for f in recorded] != tokens or not np.allclose(poses, trace.pose[:, :2], atol=1e-6):
        raise ClapError(f"{pkl}: its frames are not the ones the {preset.name} world of seed {seed} simulates now "
                        "(another seed, preset or world code wrote it); regenerate the world before rendering weather")
    cams = {c.name: c for c in rig(CAMERAS, preset.width, preset.height) if c.name in RENDERED}
    plain = _plain_jpeg(preset.width, preset.height)
    sky = tuple(int(min(255, c * dyn.brightness)) for c in SKY)
    base = root / "sensor_blobs" / plan.split
    written = 0
    for i, frame in enumerate(recorded):
        geo = None
        for condition in conditions:
            # the pickle's paths name the files: checked before writing (its tokens and poses say nothing of them)
            targets = {cam: under_root(base, weather_path(frame["cams"][cam]["data_path"], condition),
                                       f"{pkl}, frame {frame['token']}, {cam} data_path") for cam in CAMERAS}
            todo = [cam for cam in CAMERAS if condition in overwrite or not targets[cam].exists()]
            if not todo:
                continue
            if geo is None:
                geo = _geometry(scene, float(trace.s[i]), trace.movers[i])
            images = _camera_images(scene, cams, trace.pose[i], geo, sky, dyn.brightness, condition, seed, tokens[i],
                                    wanted=tuple(c for c in todo if c in RENDERED))
            for cam in todo:
                atomic_write_bytes(targets[cam], images.get(cam, plain))
                written += 1
    return written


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


DRIVABLE_AREA_FILE = Path("maps") / "drivable_area.geojson"


def drivable_area(world: str | Path) -> str | None:
    """The world's drivable-area map, or None for a world written before it had one."""
    path = Path(world) / DRIVABLE_AREA_FILE
    return str(path) if path.is_file() else None


def _drivable_area(world: dict[str, RoadScene]) -> dict:
    """The road surfaces (the two lanes and their shoulders) as one polygon per road, in map coordinates."""
    features = []
    for scene in world.values():
        road = scene.road
        ring = scene.road.corridor(0.0, road.length, RIGHT_EDGE - ROAD_SHOULDER_M, LEFT_EDGE + ROAD_SHOULDER_M)
        half = len(ring) // 2  # the right edge forwards, then the left edge back (corridor's order), then closed
        right, left = np.array(ring[:half]), np.array(ring[half:-1])
        ends = []
        for s, sign in ((0.0, -1.0), (road.length, 1.0)):
            _, _, h = road.frame_at(s)
            ends.append(sign * ROAD_RUN_ON_M * np.array([np.cos(h), np.sin(h)]))
        right = np.vstack([right[:1] + ends[0], right, right[-1:] + ends[1]])
        left = np.vstack([left[:1] + ends[1], left, left[-1:] + ends[0]])
        outline = np.vstack([right, left, right[:1]]).round(3).tolist()
        features.append({"type": "Feature", "properties": {"road": scene.name, "layer": "drivable_area"},
                         "geometry": {"type": "Polygon", "coordinates": [outline]}})
    return {"type": "FeatureCollection", "features": features}


def generate_world(preset: WorldPreset, seed: int, out: str | Path, workers: int | None = None,
                   show_progress: bool | None = None, weather: tuple[str, ...] = ()) -> WorldSummary:
    """Write the world of (preset, seed) into the empty folder ``out``; ``weather`` conditions (rain, dusk) are
    rendered too, for the WEATHER_SPLITS, and recorded in the folder's weather marker."""
    root = Path(out).resolve()
    if (root / "navsim_logs").exists() and any((root / "navsim_logs").iterdir()):
        raise ClapError(f"{root} already holds a world; choose an empty folder")
    weather = check_conditions(weather)
    world = _world(preset, seed)
    plans = plan_logs(preset, seed, world)
    conditions = [weather if plan.split in WEATHER_SPLITS else () for plan in plans]
    workers = workers or min(2, os.cpu_count() or 1)
    rows: list[dict] = []
    with progress(f"world {preset.name}", len(plans), show_progress) as advance:
        if workers == 1:
            for plan, conds in zip(plans, conditions):
                rows += generate_log(preset, seed, plan, str(root), conds)
                advance()
        else:
            with ProcessPoolExecutor(workers) as pool:
                for result in pool.map(generate_log, [preset] * len(plans), [seed] * len(plans), plans,
                                       [str(root)] * len(plans), conditions):
                    rows += result
                    advance()
    if weather:
        key = weather_marker.WeatherKey.of(preset, seed, weather_code())
        weather_marker.write(root, key, {weather_marker.pair(c, s): weather_marker.DONE
                                         for c in weather for s in WEATHER_SPLITS})
    atomic_write_bytes(root / "maps" / "roadblocks.geojson", json.dumps(_geofence(world), indent=0).encode())
    atomic_write_bytes(root / DRIVABLE_AREA_FILE, json.dumps(_drivable_area(world), indent=0).encode())
    table = pa.Table.from_pylist(rows, schema=ORACLE_SCHEMA)
    (root / "oracle").mkdir(parents=True, exist_ok=True)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    atomic_write_bytes(root / "oracle" / "labels.parquet", sink.getvalue().to_pybytes())
    frames = {split: sum(r["split"] == split for r in rows) for split in SPLITS}
    pre = [r for r in rows if r["split"] == "pretrain"]
    share = {k: sum(r["is_challenging"] and r["scenario"] == k for r in pre) / max(1, len(pre)) for k in SCENARIO_TYPES}
    return WorldSummary(root, preset.name, seed, frames, share)


def frame_cameras(preset: WorldPreset, seed: int, plan: LogPlan, frame: int,
                  condition: str = "clear") -> dict[str, np.ndarray]:
    """The rendered cameras of one frame of a world, decoded from the JPEGs the world writes (BGR), without writing
    anything: what editor and gate tests and benchmarks take as real world images."""
    scene, _, dyn, trace = _trace(preset, seed, plan)
    cams = {c.name: c for c in rig(RENDERED, preset.width, preset.height)}
    sky = tuple(int(min(255, c * dyn.brightness)) for c in SKY)
    geo = _geometry(scene, float(trace.s[frame]), trace.movers[frame])
    jpegs = _camera_images(scene, cams, trace.pose[frame], geo, sky, dyn.brightness, condition, seed,
                           token_for(seed, plan.split, plan.index, frame))
    return {c: cv2.imdecode(np.frombuffer(jpegs[c], np.uint8), cv2.IMREAD_COLOR) for c in RENDERED}
