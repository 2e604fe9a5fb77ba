"""The synthetic world: NAVSIM format round trip, determinism, camera geometry, oracle behaviour."""

from __future__ import annotations

import hashlib
import pickle
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from clap.navsim import CAMERAS
from clap.navsim.reader import read_log
from clap.navsim.roadblocks import GeofenceStrategy
from clap.navsim.writer import camera_calibration, make_frame
from clap.sim.drive import EGO_FRONT
from clap.sim.presets import preset
from clap.sim.render import box_quads, render, rig
from clap.sim.world import SPLITS, _trace, _world, generate_world, oracle_rows, plan_logs
from tests.fixtures.tiny_world import TINY  # the tiny_world fixture's preset



def _digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_of_a_world_folder(tiny_world):
    for split in SPLITS:
        assert list((tiny_world / "navsim_logs" / split).glob("*.pkl"))
        assert (tiny_world / "sensor_blobs" / split).is_dir()
    assert (tiny_world / "maps" / "roadblocks.geojson").exists()
    oracle = pd.read_parquet(tiny_world / "oracle" / "labels.parquet")
    assert list(oracle.columns)[:7] == ["token", "split", "roadblock_id", "scenario", "phase", "is_challenging", "fine_label"]
    assert set(oracle.scenario) == {"ordinary", *TINY.scenario_types}
    fine = oracle[oracle.is_challenging & (oracle.scenario != "ordinary")].fine_label
    assert fine.notna().all() and all(len(f.split("__")) == 4 for f in fine)


def test_every_log_reads_back_through_the_navsim_reader(tiny_world):
    oracle = pd.read_parquet(tiny_world / "oracle" / "labels.parquet").set_index("token")
    fence = GeofenceStrategy(tiny_world / "maps" / "roadblocks.geojson")
    total = agree = 0
    for split in SPLITS:
        for path in (tiny_world / "navsim_logs" / split).glob("*.pkl"):
            result = read_log(path, tiny_world, split)
            assert result.quarantine == [], result.quarantine[:2]
            frames = result.frames
            raw = pickle.loads(path.read_bytes())
            assert set(raw[0]) >= {"token", "cams", "anns", "can_bus", "lidar2global", "traffic_lights"}
            assigned = fence.assign(frames.translation[:, :2], frames.roadblock_ids)
            truth = oracle.loc[frames.tokens, "roadblock_id"].tolist()
            total += len(truth)
            agree += sum(a == t for a, t in zip(assigned, truth))
    assert total == len(oracle)
    assert agree / total > 0.99  # only frames exactly on a roadblock border may differ


@pytest.mark.slow  # generates the world twice
def test_same_seed_and_preset_give_identical_files(tiny_world, tmp_path):
    again = tmp_path / "again"
    generate_world(TINY, 3, again, workers=1, show_progress=False)
    assert _digests(again) == _digests(tiny_world)


def test_another_seed_gives_another_world(tmp_path):
    a = _world(TINY, 1)["main"].blocks[1].layout
    b = _world(TINY, 2)["main"].blocks[1].layout
    assert a.landmarks != b.landmarks


def _expected_pixel(frame: dict, cam: str, point: np.ndarray) -> np.ndarray:
    """Project a global point with the matrices written in the pickle, independently of the renderer."""
    c = frame["cams"][cam]
    sensor2lidar = np.eye(4)
    sensor2lidar[:3, :3], sensor2lidar[:3, 3] = c["sensor2lidar_rotation"], c["sensor2lidar_translation"]
    cam2global = frame["ego2global"] @ frame["lidar2ego"] @ sensor2lidar
    p = np.linalg.inv(cam2global) @ np.append(point, 1.0)
    uvw = c["cam_intrinsic"] @ p[:3]
    return uvw[:2] / uvw[2]


@pytest.mark.parametrize("cam, size", [("CAM_F0", (128, 72)), ("CAM_L0", (128, 72)), ("CAM_B0", (160, 90)),
                                       ("CAM_F0", (1920, 1080))])
def test_a_known_point_lands_at_the_pixel_the_pickle_predicts(cam, size):
    w, h = size
    pose = np.array([1234.0, -567.0, 0.7])
    calib = {c: camera_calibration(c, w, h) for c in CAMERAS}
    frame = make_frame(token="t" * 16, log_name="log", scene_token="s", frame_idx=0, timestamp_us=0, pose=pose,
                       calibration=calib)
    yaw_cam = {"CAM_F0": 0.0, "CAM_L0": np.radians(55), "CAM_B0": np.pi}[cam]
    ahead = np.array([np.cos(pose[2] + yaw_cam), np.sin(pose[2] + yaw_cam)])
    centre = pose[:2] + 20.0 * ahead + 1.5 * np.array([-ahead[1], ahead[0]])
    box = box_quads(centre[0], centre[1], 0.0, 0.6, 0.6, 0.6, z0=1.2)
    camera = next(c for c in rig(CAMERAS, w, h) if c.name == cam)
    img = render(camera, pose, (np.zeros((0, 4, 3)), np.zeros((0, 3))), (box, np.full((5, 3), 255.0)),
                 (0, 0, 0), (0, 0, 0))
    assert img.shape == (h, w, 3)
    ys, xs = np.nonzero(img[..., 0] > 128)
    assert len(xs) > 0
    expected = _expected_pixel(frame, cam, np.array([centre[0], centre[1], 1.5]))
    # the box's pixel centroid against its centre's projection (perspective skews a box's centroid slightly)
    tol = max(1.5, 0.004 * w)
    assert abs(xs.mean() + 0.5 - expected[0]) < tol and abs(ys.mean() + 0.5 - expected[1]) < tol


def test_images_are_valid_jpegs_of_the_preset_size(tiny_world):
    raw = pickle.loads(next((tiny_world / "navsim_logs" / "test").glob("*.pkl")).read_bytes())
    for cam in CAMERAS:
        img = cv2.imread(str(tiny_world / "sensor_blobs" / "test" / raw[5]["cams"][cam]["data_path"]))
        assert img.shape == (TINY.height, TINY.width, 3)
    assert np.allclose(raw[5]["cams"]["CAM_F0"]["cam_intrinsic"], camera_calibration("CAM_F0", TINY.width, TINY.height)["cam_intrinsic"])


def test_the_human_stops_at_the_stop_line_and_those_frames_are_challenging():
    world = _world(TINY, 3)
    plan = next(p for p in plan_logs(TINY, 3, world) if p.split == "test"
                and world["main"].blocks[p.first + 1].layout.kind == "stop_sign")
    _, blocks, _, trace = _trace(TINY, 3, plan)
    rows = oracle_rows(TINY, 3, plan, trace)
    stop_block = blocks[1]
    stop_point = stop_block.start + stop_block.layout.stop_at - EGO_FRONT
    slowest = int(np.argmin(trace.speed))
    assert trace.speed[slowest] < 0.2
    assert abs(trace.s[slowest] - stop_point) < 1.0
    assert rows[slowest]["phase"] == "during"
    approaching = [r for r, s in zip(rows, trace.s) if stop_point - 25 < s < stop_point - 5]
    assert approaching and all(r["is_challenging"] for r in approaching)
    ordinary = [r for r in rows if r["scenario"] == "ordinary" and r["phase"] == "none"]
    assert np.mean([r["is_challenging"] for r in ordinary[:10]]) == 0.0  # cruising before the scene


def test_detours_move_left_around_the_blocked_lane():
    world = _world(TINY, 3)
    plan = next(p for p in plan_logs(TINY, 3, world) if p.split == "trainval"
                and world["main"].blocks[p.first + 1].layout.kind == "blocked_lane")
    _, blocks, _, trace = _trace(TINY, 3, plan)
    car = blocks[1].start + blocks[1].layout.boxes[0].s
    beside = np.abs(trace.s - car) < 3
    assert beside.any() and np.all(trace.d[beside] > 3.0)


def test_the_demo_world_lays_every_long_tail_type_once():
    from clap.sim.scenarios import SCENARIO_TYPES

    kinds = [b.layout.kind for b in _world(preset("demo"), 0)["main"].blocks]
    assert [k for k in kinds if k != "ordinary"] == list(SCENARIO_TYPES)


def test_pretraining_keeps_each_scenario_in_the_long_tail():
    demo = preset("demo")
    world = _world(demo, 0)
    rows = [r for p in plan_logs(demo, 0, world) if p.split == "pretrain" for r in oracle_rows(demo, 0, p)]
    for kind in ("construction", "stop_sign", "blocked_lane", "crosswalk", "sharp_curve", "slow_bus"):
        share = np.mean([r["is_challenging"] and r["scenario"] == kind for r in rows])
        assert 0 < share <= 0.02, (kind, share)


def test_the_intro_preset_lays_three_long_tail_types_and_refuses_an_unknown_one():
    from clap.errors import ClapError
    from clap.sim.presets import WorldPreset

    intro = preset("intro")
    world = _world(intro, 0)
    kinds = [b.layout.kind for b in world["main"].blocks]
    # each long-tail roadblock between ordinary ones, in the preset's order
    assert kinds == ["ordinary", "construction", "ordinary", "stop_sign", "ordinary", "blocked_lane", "ordinary"]
    # a layout is drawn from the seed and its place on the road: these are the demo world's first seven
    demo = _world(preset("demo"), 0)["main"].blocks[:len(kinds)]
    assert [repr(b.layout) for b in world["main"].blocks] == [repr(b.layout) for b in demo]
    assert len(world["suburb"].blocks) == intro.suburb_roadblocks
    plans = plan_logs(intro, 0, world)
    assert sum(p.split == "test" for p in plans) == 3 * intro.test_traversals
    with pytest.raises(ClapError, match="scenario_types .*roundabout.*expected distinct names"):
        WorldPreset("x", 1, 2, 2, 1, (2, 3), 1, 1, scenario_types=("construction", "roundabout"))
    with pytest.raises(ClapError, match="expected distinct names"):
        WorldPreset("x", 1, 2, 2, 1, (2, 3), 1, 1, scenario_types=("construction", "construction"))
