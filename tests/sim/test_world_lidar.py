"""The world's lidar sweeps: the devkit's binary .pcd layout, points on the scene's surfaces, one file per frame."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from clap.errors import InputFormatError
from clap.navsim.pcd import parse_pcd, read_pcd
from clap.navsim.writer import LIDAR_TO_EGO
from clap.sim.lidar import AZIMUTH, MAX_RANGE, RING_ELEVATION, pcd_bytes, scan
from clap.sim.render import box_quads
from clap.sim.world import SPLITS

EMPTY = (np.zeros((0, 4, 3)), np.zeros((0, 3)))
GRASS = (70, 125, 80)
POSE = np.array([300.0, -40.0, 0.7])  # any global pose: points come back in the lidar frame


def _ahead(distance: float, lateral: float = 0.0) -> np.ndarray:
    """Global x, y of a point ``distance`` m ahead of the rear axle of POSE and ``lateral`` m to its left."""
    c, s = np.cos(POSE[2]), np.sin(POSE[2])
    return POSE[:2] + distance * np.array([c, s]) + lateral * np.array([-s, c])


def _ground_quad(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    """A flat world quad spanning ego-frame x0..x1, y0..y1 of POSE."""
    corners = [_ahead(x0, y0), _ahead(x1, y0), _ahead(x1, y1), _ahead(x0, y1)]
    return np.array([[x, y, 0.0] for x, y in corners])


def test_the_header_is_the_devkits_binary_layout():
    """nuplan-devkit's PointCloud.parse_header reads these ten keys in order (comment lines skipped) and
    to_pcd_bin2 picks x y z intensity ring lidar_info; DATA binary is the only data it accepts."""
    points = np.arange(18, dtype=np.float32).reshape(3, 6)
    data = pcd_bytes(points)
    head, body = data.split(b"DATA binary\n", 1)
    lines = head.decode("ascii").splitlines()
    assert lines[0].startswith("#")
    assert lines[1:] == ["VERSION 0.7", "FIELDS x y z intensity ring lidar_info", "SIZE 4 4 4 1 1 1",
                         "TYPE F F F U U U", "COUNT 1 1 1 1 1 1", "WIDTH 3", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0",
                         "POINTS 3"]
    assert len(body) == 3 * 15  # packed little-endian records (3 float32, 3 uint8), nothing after them
    rows = np.frombuffer(body, dtype=[("xyz", "<f4", 3), ("rest", "u1", 3)])
    assert np.array_equal(rows["xyz"], points[:, :3]) and np.array_equal(rows["rest"], points[:, 3:])
    sweep = parse_pcd(data)
    assert sweep.points.shape == (6, 3) and sweep.points.dtype == np.float32
    assert np.array_equal(sweep.points, points.T)
    with pytest.raises(ValueError, match="ring must hold whole numbers"):
        pcd_bytes(np.array([[0, 0, 0, 10, 300, 0]]))


def test_the_reader_reads_other_field_types_and_names_the_file_on_a_bad_header(tmp_path):
    header = ("VERSION 0.7\nFIELDS x y z intensity ring lidar_info\nSIZE 4 4 4 4 2 1\nTYPE F F F F U I\n"
              "COUNT 1 1 1 1 1 1\nWIDTH 1\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\nDATA binary\n")
    body = np.array([(1.0, 2.0, 3.0, 200, 31, 4)], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                                          ("intensity", "<f4"), ("ring", "<u2"), ("lidar_info", "i1")])
    assert parse_pcd(header.encode() + body.tobytes()).points[:, 0].tolist() == [1, 2, 3, 200, 31, 4]
    bad = tmp_path / "bad.pcd"
    bad.write_bytes(header.replace("DATA binary", "DATA ascii").encode() + b"1 2 3 4 5 6\n")
    with pytest.raises(InputFormatError, match=r"bad\.pcd.*DATA ascii"):
        read_pcd(bad)
    short = tmp_path / "short.pcd"
    short.write_bytes(pcd_bytes(np.zeros((5, 6)))[:-4])
    with pytest.raises(InputFormatError, match=r"short\.pcd.*5 points"):
        read_pcd(short)
    with pytest.raises(InputFormatError, match=r"odd\.pcd.*no field ring"):
        parse_pcd(header.replace(" ring ", " rings ").encode() + body.tobytes(), "odd.pcd")


def test_an_empty_scene_is_flat_ground_out_to_the_range():
    points = scan(POSE, EMPTY, EMPTY, EMPTY, GRASS)
    assert np.allclose(points[:, 2], -LIDAR_TO_EGO[2])  # the road, seen from the lidar's height
    rng = np.linalg.norm(points[:, :3], axis=1)
    assert rng.max() <= MAX_RANGE + 1e-4
    downward = RING_ELEVATION < -np.arcsin(LIDAR_TO_EGO[2] / MAX_RANGE)
    assert set(points[:, 4].astype(int)) == set(np.flatnonzero(downward))
    assert len(points) == downward.sum() * len(AZIMUTH)
    grass = float(np.dot(GRASS, [0.114, 0.587, 0.299]))  # its brightness, dimmed by the grazing incidence
    assert np.all((points[:, 3] >= np.floor(grass / 2)) & (points[:, 3] <= np.ceil(grass)))


def test_a_box_ahead_returns_points_at_its_distance_and_hides_the_ground_behind_it():
    centre = _ahead(25.0)
    box = box_quads(centre[0], centre[1], POSE[2], 2.0, 2.0, 2.0)  # front face at ego x = 24
    points = scan(POSE, EMPTY, EMPTY, (box, np.full((5, 3), 200.0)), GRASS)
    on_box = points[points[:, 2] > -LIDAR_TO_EGO[2] + 0.05]
    assert len(on_box) > 5
    assert np.allclose(on_box[:, 0], 24.0 - LIDAR_TO_EGO[0], atol=1e-3)  # the face the lidar sees, lidar frame
    assert np.all(np.abs(on_box[:, 1]) <= 1.0 + 1e-6) and np.all(on_box[:, 2] <= 2.0 - LIDAR_TO_EGO[2] + 1e-6)
    ground = points[points[:, 2] <= -LIDAR_TO_EGO[2] + 0.05]
    shadow = (ground[:, 0] > 24.0) & (np.abs(ground[:, 1]) < 0.5 * ground[:, 0] / 25.0)
    assert not shadow.any()  # nothing is seen through the box


def test_lane_paint_returns_more_light_than_asphalt():
    road = _ground_quad(2.0, 40.0, -3.0, 3.0)
    paint = _ground_quad(2.0, 40.0, -0.5, 0.5)
    points = scan(POSE, (road[None], np.array([[72.0, 72.0, 72.0]])), (paint[None], np.array([[225.0] * 3])),
                  EMPTY, GRASS)
    near_axis = (points[:, 0] > 5) & (points[:, 0] < 30)
    on_paint = near_axis & (np.abs(points[:, 1]) < 0.3)
    on_road = near_axis & (np.abs(points[:, 1]) > 1.0) & (np.abs(points[:, 1]) < 2.5)
    assert on_paint.any() and on_road.any()
    assert points[on_paint, 3].min() > 1.5 * points[on_road, 3].max()


def test_every_frame_of_the_world_has_a_sweep_on_its_scene(tiny_world):
    checked = 0
    for split in SPLITS:
        for pkl in sorted((tiny_world / "navsim_logs" / split).glob("*.pkl")):
            frames = pickle.loads(pkl.read_bytes())
            for k, frame in enumerate(frames):
                path = tiny_world / "sensor_blobs" / split / frame["lidar_path"]
                assert path.exists(), path
                if k % 10:
                    continue  # every file exists; one frame in ten is parsed and checked against its boxes
                pts = read_pcd(path).points.T  # (N, 6)
                assert len(pts) > 1000
                # into the ego frame through the pickle's own lidar2ego, then against the frame's annotated boxes
                ego = pts[:, :3] @ frame["lidar2ego"][:3, :3].T + frame["lidar2ego"][:3, 3]
                on_road = np.abs(ego[:, 2]) < 1e-5  # the ground plane is the ego frame's z = 0
                assert on_road.mean() > 0.3
                above = ego[~on_road]
                boxes = frame["anns"]["gt_boxes"]
                inside = np.zeros(len(above), bool)
                for x, y, z, length, width, height, yaw in boxes:
                    c, s = np.cos(yaw), np.sin(yaw)
                    dx, dy = above[:, 0] - x, above[:, 1] - y
                    u, v = c * dx + s * dy, -s * dx + c * dy
                    inside |= ((np.abs(u) <= length / 2 + 0.05) & (np.abs(v) <= width / 2 + 0.05)
                               & (np.abs(above[:, 2] - z) <= height / 2 + 0.05))
                # annotations reach 60 m of arc length; a wide building just beyond may still show a few points
                assert inside.mean() > 0.95, (path, inside.mean())
                checked += 1
    assert checked > 20
