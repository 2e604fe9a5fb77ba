"""Safety sub-scores (clap.evaluate.safety): the ground truth drives safely, and each way of driving badly is seen."""

from __future__ import annotations

import json

import numpy as np
import pytest

from clap.errors import InputFormatError
from clap.evaluate.drivable import read_drivable_area
from clap.evaluate.safety import Scene, boxes_in_frame, comfort, footprint, overlaps, progress, score
from clap.evaluate.scenes import sample_scenes
from tests.navsim.test_annotations import _ingest


def _straight(speed=8.0, lateral=None):
    t = np.arange(1, 9) * 0.5
    y = np.zeros(8) if lateral is None else np.asarray(lateral, dtype=np.float64)
    return np.column_stack([speed * t, y, np.zeros(8)])


def _scene(boxes=(), names=(), tracks=None, velocities=None, moving=None):
    """The same boxes (ego frame of the sample) at every step; ``moving`` (vx, vy) per box moves them on."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    tracks = list(tracks or [f"t{k}" for k in range(len(boxes))])
    moving = np.zeros((len(boxes), 2)) if moving is None else np.asarray(moving, dtype=np.float64)
    corners, vels = [], []
    for k in range(9):
        shifted = boxes.copy()
        shifted[:, :2] += moving * 0.5 * k
        corners.append(boxes_in_frame(shifted, np.zeros(3)))
        vels.append(moving.copy())
    return Scene(corners, vels, [list(names)] * 9, [tracks] * 9)


def test_separating_axes():
    square = footprint(np.array([0.0, 0.0, 0.0]))
    assert overlaps(square, square)
    assert not overlaps(square, square + [0.0, 2.4])  # width 2.297: just apart
    assert overlaps(square, square + [0.0, 2.2])
    turned = footprint(np.array([0.0, 2.5, np.pi / 4]))  # its lowest corner dips under the square's side
    assert overlaps(square, turned) and not overlaps(square, turned + [0.0, 3.0])


def test_a_plan_through_a_cone_and_one_into_a_car_collide_and_the_straight_one_does_not():
    cone = [20.0, 3.0, 0.4, 0.5, 0.5, 0.8, 0.0]
    car = [20.0, -3.0, 0.75, 4.5, 1.9, 1.5, 0.0]
    scene = _scene([cone, car], ["traffic_cone", "vehicle"])
    straight = _straight()
    assert score(straight, straight, scene, None).nc == 1.0
    into_cone = score(_straight(lateral=np.linspace(0.4, 3.2, 8)), straight, scene, None)
    assert (into_cone.nc, into_cone.collided_with) == (0.5, "traffic_cone")  # a static object: half, as NAVSIM
    into_car = score(_straight(lateral=-np.linspace(0.4, 3.2, 8)), straight, scene, None)
    assert (into_car.nc, into_car.collided_with) == (0.0, "vehicle") and into_car.pdm is None  # no map: no pdm


def test_standing_still_or_hit_from_behind_is_not_the_egos_fault_but_closing_in_on_a_car_is():
    behind = [-12.0, 0.0, 0.75, 4.5, 1.9, 1.5, 0.0]
    rear_ender = _scene([behind], ["vehicle"], moving=[[12.0, 0.0]])  # runs through the ego from behind
    stopped = np.zeros((8, 3))
    assert score(stopped, stopped, rear_ender, None).nc == 1.0
    assert score(_straight(2.0), _straight(2.0), rear_ender, None).nc == 1.0
    ahead = _scene([[14.0, 0.0, 0.75, 4.5, 1.9, 1.5, 0.0]], ["vehicle"])  # a stalled car in the lane
    fast = score(_straight(8.0), _straight(8.0), ahead, None)
    assert fast.nc == 0.0 and fast.ttc == 0.0
    # stopping 3 m short of it: no collision, but the time to collision was under a second on the way
    short = np.column_stack([np.minimum(np.arange(1, 9) * 3.0, 7.0), np.zeros(8), np.zeros(8)])
    braked = score(short, _straight(8.0), ahead, None)
    assert braked.nc == 1.0 and braked.ep < 0.25


def test_progress_and_comfort():
    gt = _straight(8.0)
    assert progress(gt, gt) == 1.0 and progress(_straight(4.0), gt) == pytest.approx(0.5)
    assert progress(_straight(-1.0), gt) == 0.0 and progress(_straight(1.0), _straight(0.5)) == 1.0  # under 5 m
    assert comfort(gt) == 1.0
    jerky = gt.copy()
    jerky[3:, 0] += 3.0  # 3 m jump in half a second
    assert comfort(jerky) == 0.0


def test_the_drivable_area_has_holes_and_refuses_what_is_not_a_polygon(tmp_path):
    outer = [[0, 0], [10, 0], [10, 10], [0, 10], [0, 0]]
    hole = [[4, 4], [6, 4], [6, 6], [4, 6], [4, 4]]
    path = tmp_path / "area.geojson"
    path.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {}, "geometry": {"type": "Polygon", "coordinates": [outer, hole]}},
        {"type": "Feature", "properties": {}, "geometry": {"type": "MultiPolygon",
                                                           "coordinates": [[[[20, 0], [30, 0], [30, 5], [20, 0]]]]}}]}))
    area = read_drivable_area(path)
    assert area.contains(np.array([[1, 1], [5, 5], [11, 1], [28, 1], [21, 4]])).tolist() == [True, False, False, True, False]
    on = area.in_ego_frame(np.array([5.0, 1.0, np.pi / 2]))  # facing +y from (5, 1)
    assert on(np.array([[2.0, 0.0], [4.0, 0.0], [0.0, -6.0]])).tolist() == [True, False, False]
    path.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "geometry": {"type": "LineString", "coordinates": [[0, 0], [1, 1]]}}]}))
    with pytest.raises(InputFormatError, match="feature 0 has geometry 'LineString'; expected a Polygon"):
        read_drivable_area(path)


def test_the_worlds_ground_truth_drives_without_collision_on_the_drivable_area(tiny_world, tmp_path):
    """Every logged future of the world (the human driver, left-lane traffic making room for its detours) has no
    collision, stays on the road surface, keeps a second's time to collision and makes its own progress."""
    cat = _ingest(tiny_world, "trainval", tmp_path / "cat")
    _ingest(tiny_world, "test", tmp_path / "cat")
    frames, samples = cat.read_table("frames").to_pandas(), cat.read_table("samples").to_pandas()
    scenes = sample_scenes(frames, samples, cat.read_table("annotations").to_pandas())
    area = read_drivable_area(tiny_world / "maps" / "drivable_area.geojson")
    pose = frames.set_index("token")[["x", "y", "heading"]]
    scored = 0
    for s in samples.itertuples():
        gt = np.array([list(p) for p in s.future])
        r = score(gt, gt, scenes[s.token], area.in_ego_frame(pose.loc[s.token].to_numpy()))
        assert (r.nc, r.dac, r.ttc, r.ep) == (1.0, 1.0, 1.0, 1.0), (s.token, s.roadblock_id, r)
        scored += 1
    assert scored == len(samples) > 200
    # and the scene is the world's: a plan straight on through the blocked lane's stalled car collides with it
    blocked = samples[samples.roadblock_id.str.contains("blocked_lane")]
    hits = [score(_straight(8.0), np.array([list(p) for p in s.future]), scenes[s.token], None).collided_with
            for s in blocked.itertuples()]
    assert "vehicle" in hits


def test_frames_are_scored_from_the_catalog_and_a_frame_without_a_whole_scene_is_left_unscored(tiny_world, tmp_path):
    """SafetyInputs reads a held-out frame's scene, future and pose from the catalog: the ground truth of every
    scored frame has no collision and stays on the road; a plan swerving 4 m left leaves the drivable area."""
    from clap.evaluate.frame_safety import SafetyInputs
    from clap.sim.world import drivable_area

    cat = _ingest(tiny_world, "test", tmp_path / "cat")
    samples = cat.read_table("samples").to_pandas()
    tokens = samples.token.tolist()
    gt = np.stack([np.array([list(p) for p in f]) for f in samples.future])
    inputs = SafetyInputs.load(cat, tokens + ["0" * 16], drivable_area(tiny_world))
    truth = inputs.score(tokens + ["0" * 16], np.concatenate([gt, gt[:1]]))
    assert truth.scored[:-1].all() and not truth.scored[-1]  # an unknown token: no scene, no score
    assert not truth.collided.any() and np.nanmin(truth.values["dac"]) == 1.0
    summary = truth.subset(np.ones(len(tokens) + 1, dtype=bool))
    assert summary["n_scored"] == len(tokens) and summary["collision_rate"] == 0.0 and summary["dac"] == 1.0
    swerve = gt.copy()
    swerve[:, :, 1] += np.linspace(0.5, 8.0, 8)  # 8 m left by the end: over the left edge of every road
    off = inputs.score(tokens, swerve)
    assert np.nanmean(off.values["dac"]) < 0.2 and np.nanmean(off.values["pdm"]) < np.nanmean(truth.values["pdm"])
    # a plan that is not finite is unscored, not collision-free
    broken = gt.copy()
    broken[0, 3, 0] = np.nan
    assert not inputs.score(tokens, broken).scored[0] and inputs.score(tokens, broken).scored[1:].all()
    # no map: the map's two scores are not scored, the rest are
    bare = SafetyInputs.load(cat, tokens).score(tokens, gt)
    assert np.isnan(bare.values["dac"]).all() and np.isnan(bare.values["pdm"]).all() and bare.scored.all()
