"""Annotated boxes (NAVSIM's anns): the world writes them as NAVSIM logs carry them, ingestion reads and checks them."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest

from clap.catalog import Catalog
from clap.navsim.staging import commit_ingest, ingest_config_hash, stage_log
from clap.navsim.discover import discover_logs
from clap.navsim.reader import read_log
from clap.navsim.roadblocks import make_strategy
from clap.navsim.settings import IngestSettings
from tests.fixtures.navsim_logs import SPLIT, fixture_frames, write_fixture_log

DT = 0.5  # s between NAVSIM frames


def _ingest(root, split, catalog_root, strategy="geofence"):
    geofence = str(root / "maps" / "roadblocks.geojson") if strategy == "geofence" else None
    settings = IngestSettings(split=split, strategy=strategy, geofence=geofence)
    rb = make_strategy(settings.strategy, settings.geofence)
    cat = Catalog(catalog_root)
    staged = [stage_log(cat, ref, settings, rb) for ref in discover_logs(root, split)]
    commit_ingest(cat, staged, settings, ingest_config_hash(settings, rb), "test-code", str(root))
    return cat


def _to_global(frame, xy):
    c, s = np.cos(frame["heading"]), np.sin(frame["heading"])
    return np.array([frame["x"] + c * xy[0] - s * xy[1], frame["y"] + s * xy[0] + c * xy[1]])


def test_the_worlds_boxes_keep_one_track_per_object_and_move_at_their_velocity(tiny_world, tmp_path):
    cat = _ingest(tiny_world, "trainval", tmp_path / "cat")
    frames = {r["token"]: r for r in cat.read_table("frames").to_pylist()}
    anns = cat.read_table("annotations").to_pylist()
    assert {a["token"] for a in anns} == set(frames)  # every world frame carries its scene
    assert not [q for q in cat.read_table("quarantine").to_pylist() if q["action"] in ("dropped_box", "dropped_annotations")]

    # per track: (timestamp, global centre, global velocity, class, log) in time order
    seen = defaultdict(list)
    for a in anns:
        f = frames[a["token"]]
        assert a["n_boxes"] == len(a["boxes"]) == len(a["track_tokens"]) and a["n_dropped"] == 0
        assert len(set(a["track_tokens"])) == a["n_boxes"] and len(set(a["instance_tokens"])) == a["n_boxes"]
        for trk, name, box, vel in zip(a["track_tokens"], a["names"], a["boxes"], a["velocities"]):
            c, s = np.cos(f["heading"]), np.sin(f["heading"])
            seen[trk].append((f["timestamp_us"], _to_global(f, box), np.array([c * vel[0] - s * vel[1], s * vel[0] + c * vel[1]]),
                              name, f["log_name"]))
    instance = [t for a in anns for t in a["instance_tokens"]]
    assert len(instance) == len(set(instance))  # one instance token per box, never reused

    moving = static = 0
    for trk, obs in seen.items():
        obs.sort(key=lambda o: o[0])
        assert len({o[3] for o in obs}) == 1 and len({o[4] for o in obs}) == 1, trk  # one object of one log
        for (t0, p0, v0, *_), (t1, p1, v1, *_) in zip(obs, obs[1:]):
            if t1 - t0 > DT * 1e6 * 1.5:
                continue  # out of sight between
            step = (p1 - p0) / ((t1 - t0) / 1e6)
            speed = np.linalg.norm(v0)
            if speed == 0 and np.linalg.norm(v1) == 0:
                # a parked car, a cone or a pedestrian waiting at the kerb stays where it is
                np.testing.assert_allclose(p1, p0, atol=1e-6)
                static += 1
            elif speed > 1.0 and np.linalg.norm(v1) > 1.0:
                # moved by its velocity: the mean of the two ends over the half second, within the road's bend
                assert np.linalg.norm(step - (v0 + v1) / 2) < 0.15 * speed + 0.2, (trk, step, v0, v1)
                moving += 1
    assert moving > 20 and static > 100


def test_bad_boxes_are_quarantined_one_by_one_and_the_frames_go_on(tmp_path):
    frames = fixture_frames(n=6)
    good = {"gt_boxes": np.array([[5.0, 0.0, 0.8, 4.5, 1.9, 1.5, 0.1], [12.0, 3.0, 0.4, 0.5, 0.5, 0.8, 0.0]]),
            "gt_names": np.array(["vehicle", "traffic_cone"]), "gt_velocity_3d": np.array([[3.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
            "instance_tokens": ["i0", "i1"], "track_tokens": ["t0", "t1"]}

    def with_boxes(boxes=None, names=None, tracks=None, **extra):
        anns = {k: (v.copy() if isinstance(v, np.ndarray) else list(v)) for k, v in good.items()}
        if boxes is not None:
            anns["gt_boxes"] = np.array(boxes)
        if names is not None:
            anns["gt_names"] = np.array(names)
        if tracks is not None:
            anns["track_tokens"] = tracks
        anns.update(extra)
        return anns

    def mutate(fr):
        fr[0]["anns"] = with_boxes()
        fr[1]["anns"] = with_boxes(boxes=[[np.nan, 0, 0, 4, 2, 1.5, 0], good["gt_boxes"][1]])
        fr[2]["anns"] = with_boxes(boxes=[[5, 0, 0.8, -4.5, 1.9, 1.5, 0], [1e5, 0, 0, 1, 1, 1, 0]])
        fr[3]["anns"] = with_boxes(names=["vehicle", "spaceship"], tracks=["t0", "t0"])
        fr[4]["anns"] = with_boxes(gt_velocity_3d=np.zeros((3, 3)))
        fr[5]["anns"] = ["not", "a", "dict"]

    path = write_fixture_log(tmp_path, frames, mutate=mutate)
    result = read_log(path, tmp_path, SPLIT)
    f = result.frames
    assert len(f) == 6  # a bad box never costs its frame
    by_frame = defaultdict(list)
    for q in result.quarantine:
        by_frame[q.frame_index].append(q)
        assert q.source == f"navsim_logs/{SPLIT}/log-a.pkl" and q.token == frames[q.frame_index]["token"]
        assert q.reason.startswith(f"{q.source} frame {q.frame_index} (token {q.token}): ")
    assert 0 not in by_frame and len(f.scenes[0]) == 2 and f.scenes[0].dropped == 0
    assert [q.action for q in by_frame[1]] == ["dropped_box"] and "box 0" in by_frame[1][0].reason
    assert "not finite" in by_frame[1][0].reason and f.scenes[1].track_tokens == ["t1"] and f.scenes[1].dropped == 1
    assert ["size" in by_frame[2][0].reason, "beyond 1000 m" in by_frame[2][1].reason] == [True, True]
    assert len(f.scenes[2]) == 0 and f.scenes[2].dropped == 2
    assert [q.action for q in by_frame[3]] == ["dropped_box"]  # the class is checked before the track
    assert "box 1: class 'spaceship' is not one of NAVSIM's" in by_frame[3][0].reason and f.scenes[3].names == ["vehicle"]
    assert [q.action for q in by_frame[4]] == ["dropped_annotations"] and "lengths disagree" in by_frame[4][0].reason
    assert [q.action for q in by_frame[5]] == ["dropped_annotations"] and "expected a dict" in by_frame[5][0].reason
    assert f.scenes[4] is None and f.scenes[5] is None


def test_a_duplicated_track_in_one_frame_is_dropped_and_a_frame_without_anns_has_no_scene(tmp_path):
    frames = fixture_frames(n=3)

    def mutate(fr):
        fr[0]["anns"] = {"gt_boxes": np.zeros((2, 7)) + [1, 1, 1, 1, 1, 1, 0], "gt_names": ["barrier", "barrier"],
                         "gt_velocity_3d": np.zeros((2, 3)), "instance_tokens": ["a", "b"], "track_tokens": ["t", "t"]}
        fr[1]["anns"] = {"gt_boxes": np.zeros((0, 7)), "gt_names": np.zeros(0, "<U16"),
                         "gt_velocity_3d": np.zeros((0, 3)), "instance_tokens": [], "track_tokens": []}
        del fr[2]["anns"]  # NAVSIM's private test split carries none

    cat = _ingest_fixture(tmp_path, frames, mutate)
    rows = {r["token"]: r for r in cat.read_table("annotations").to_pylist()}
    assert set(rows) == {frames[0]["token"], frames[1]["token"]}  # no scene is not an empty scene
    first = rows[frames[0]["token"]]
    assert (first["n_boxes"], first["n_dropped"], first["track_tokens"]) == (1, 1, ["t"])
    assert rows[frames[1]["token"]]["n_boxes"] == 0 and rows[frames[1]["token"]]["boxes"] == []
    q = cat.read_table("quarantine").to_pylist()
    assert [(r["action"], r["frame_index"]) for r in q] == [("dropped_box", 0)]
    assert "box 1: track token t is box 0's too" in q[0]["reason"]


def _ingest_fixture(tmp_path, frames, mutate):
    write_fixture_log(tmp_path / "navsim", frames, mutate=mutate)
    return _ingest(tmp_path / "navsim", SPLIT, tmp_path / "cat", strategy="navsim-route")


@pytest.mark.parametrize("anns", [
    {"gt_boxes": "boxes", "gt_names": [], "gt_velocity_3d": [], "instance_tokens": [], "track_tokens": []},
    {"gt_boxes": [[1, 2], [3]], "gt_names": [], "gt_velocity_3d": [], "instance_tokens": [], "track_tokens": []},
    {"gt_boxes": np.zeros((1, 7)), "gt_names": "vehicle", "gt_velocity_3d": np.zeros((1, 3)),
     "instance_tokens": ["a"], "track_tokens": ["b"]},
    {"gt_boxes": np.zeros((1, 7))},
])
def test_anns_that_do_not_fit_together_leave_the_frame_without_a_scene(tmp_path, anns):
    frames = fixture_frames(n=2)

    def mutate(fr):
        fr[0]["anns"] = anns

    result = read_log(write_fixture_log(tmp_path, frames, mutate=mutate), tmp_path, SPLIT)
    assert len(result.frames) == 2 and result.frames.scenes[0] is None
    assert [q.action for q in result.quarantine] == ["dropped_annotations"]
    assert "expected" in result.quarantine[0].reason and result.quarantine[0].frame_index == 0
