"""The labeling core without any API: taxonomy, answer validation, the request, costs, triage, the kinematic rule."""

from __future__ import annotations

import base64
import math

import cv2
import numpy as np
import pytest

from clap.errors import ClapError
from clap.labeling.cost import Usage, image_tokens
from clap.labeling.labelers import LabelerSpec, load_instructions
from clap.labeling.kinematic import KinematicLabeler, KinematicSettings
from clap.labeling.plan import estimate_cost
from clap.labeling.request import request_key, request_params
from clap.labeling.routes import RouteFrame, RouteInput
from clap.labeling.segments import TOOL_NAME, LabelValidationError, parse_segments
from clap.labeling.settings import LabelSettings
from clap.labeling.taxonomy import load_taxonomy
from clap.labeling.triage import worth_sending
from clap.navsim.map_context import MapContext
from clap.partition.validation import LabeledSegment, validate_route

PROMPT = load_instructions(LabelerSpec("claude"))
TAXONOMY = PROMPT.taxonomy


def seg(a, b, **labels):
    base = {"start_frame": a, "end_frame": b, "longitudinal": "stop_static", "lateral": "lane_keep",
            "component": "yield_stop_high", "uncertainty": "low", "reasoning": "a stop line"}
    return {**base, **labels}


def test_the_taxonomy_holds_the_papers_values_and_a_file_without_them_is_refused(tmp_path):
    for axis, values in {"longitudinal": ["stop_static", "yield_agent", "speed_adapt", "keep_speed"],
                         "lateral": ["lane_keep", "nudge_out", "turn"],
                         "component": ["yield_stop_high", "critical_obj_high", "odd_construction", "none"],
                         "uncertainty": ["low", "medium", "high"]}.items():
        assert set(values) <= set(TAXONOMY.allowed(axis))
    bad = tmp_path / "taxonomy.yaml"
    bad.write_text("longitudinal: {stop_static: x}\nlateral: {lane_keep: x}\ncomponent: {none: x}\n"
                   "uncertainty: {low: x}\n")
    with pytest.raises(ClapError, match="lacks the paper's value"):
        load_taxonomy(bad)


def test_a_valid_answer_parses_in_time_order():
    out = parse_segments({"segments": [seg(6, 9), seg(0, 2, longitudinal="speed_adapt")]}, 14, TAXONOMY)
    assert [(s.start_frame, s.end_frame) for s in out] == [(0, 2), (6, 9)]
    assert out[1].fine_label == "stop_static__lane_keep__yield_stop_high__low"
    assert parse_segments({"segments": []}, 14, TAXONOMY) == ()


@pytest.mark.parametrize("answer, words", [
    ({"segments": [seg(0, 2, longitudinal="brake_hard")]}, "longitudinal"),
    ({"segments": [seg(3, 14)]}, "outside the route's frames 0..13"),
    ({"segments": [seg(-1, 2)]}, "outside"),
    ({"segments": [seg(5, 4)]}, "comes before start_frame"),
    ({"segments": [seg(0, 5), seg(5, 8)]}, "overlap"),
    ({"segments": [{**seg(0, 2), "confidence": 0.9}]}, "confidence"),
    ({"segments": [{k: v for k, v in seg(0, 2).items() if k != "reasoning"}]}, "reasoning"),
    ({"segments": [seg("0", 2)]}, "start_frame"),
    ({"segs": []}, "segments"),
])
def test_an_invalid_answer_is_refused_with_what_is_wrong(answer, words):
    with pytest.raises(LabelValidationError, match=words):
        parse_segments(answer, 14, TAXONOMY)


def _route(tmp_path, n=14, speed=None, heading=None, xy=None, map_context=None, size=(160, 90)) -> RouteInput:
    speed = np.full(n, 10.0) if speed is None else np.asarray(speed, float)
    heading = np.zeros(n) if heading is None else np.asarray(heading, float)
    if xy is None:
        xy = np.zeros((n, 2))
        for i in range(1, n):
            step = 0.25 * (speed[i - 1] + speed[i])
            xy[i] = xy[i - 1] + step * np.array([math.cos(heading[i - 1]), math.sin(heading[i - 1])])
    frames = []
    for i in range(n):
        path = tmp_path / f"f{i}.jpg"
        if not path.exists():
            cv2.imwrite(str(path), np.full((size[1], size[0], 3), 40 + 10 * i, np.uint8))
        dh = 0.0 if i == 0 else math.degrees(heading[i] - heading[i - 1])
        accel = 0.0 if i == 0 else (speed[i] - speed[i - 1]) / 0.5
        frames.append(RouteFrame(f"tok{i:02d}", 0.5 * i, float(speed[i]), accel, dh, float(xy[i, 0]),
                                 float(xy[i, 1]), float(heading[i]), str(path)))
    return RouteInput("log-a:tok00", "rb-1", "trainval", "log-a", tuple(frames),
                      map_context or MapContext("yes", "2", "arterial"))


def test_the_request_carries_every_frame_with_its_line_and_a_cached_prefix(tmp_path):
    route = _route(tmp_path, size=(1920, 1080))
    params = request_params(route, LabelSettings(), PROMPT)
    assert params["tool_choice"] == {"type": "tool", "name": TOOL_NAME}
    assert params["tools"][0]["strict"] is True
    assert params["system"][-1]["cache_control"] == {"type": "ephemeral"}
    assert "yield_stop_high" in params["system"][0]["text"]  # the taxonomy is in the shared prefix
    content = params["messages"][0]["content"]
    assert "intersection yes, lanes 2, road type arterial" in content[0]["text"]
    images = [c for c in content if c["type"] == "image"]
    lines = [c["text"] for c in content[1:] if c["type"] == "text"]
    assert len(images) == len(lines) == 14
    assert lines[3].startswith("Frame 3: t = 1.5 s, speed 10.0 m/s")
    decoded = cv2.imdecode(np.frombuffer(base64.b64decode(images[0]["source"]["data"]), np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (450, 800, 3)  # downscaled from 1920x1080
    assert "temperature" not in params  # this SDK's create() has no such argument: it goes through extra_body


def test_the_request_key_changes_with_what_is_shown_and_how_it_is_asked(tmp_path):
    route = _route(tmp_path)
    base = request_key(route, LabelSettings(), PROMPT)
    assert base == request_key(route, LabelSettings(max_concurrency=9), PROMPT)  # how it is sent: same request
    assert base != request_key(route, LabelSettings(image_width=640, image_height=360), PROMPT)
    assert base != request_key(route, LabelSettings(model="claude-opus-4-6"), PROMPT)
    cv2.imwrite(route.frames[5].image, np.full((90, 160, 3), 200, np.uint8))  # one image's bytes change
    assert base != request_key(route, LabelSettings(), PROMPT)


def test_image_tokens_and_usage_dollars_follow_the_published_prices():
    assert image_tokens(800, 450) == 480
    assert image_tokens(1920, 1080) <= 1600  # shrunk to about 1.15 megapixels first
    usage = Usage(input_tokens=1_000_000, output_tokens=100_000, cache_read_input_tokens=1_000_000)
    assert usage.dollars("claude-sonnet-4-6", batch=False) == pytest.approx(3.0 + 1.5 + 0.3)
    assert usage.dollars("claude-sonnet-4-6", batch=True) == pytest.approx((3.0 + 1.5 + 0.3) / 2)
    with pytest.raises(ClapError, match="no price known"):
        usage.dollars("gpt-9", batch=False)


def test_batch_and_a_small_image_cost_a_fraction_of_full_size_sync(tmp_path):
    routes = [_route(tmp_path)] * 20
    small = estimate_cost(routes, PROMPT, LabelSettings(mode="batch"))
    full = estimate_cost(routes, PROMPT, LabelSettings(image_width=1920, image_height=1080))
    assert small.requests == full.requests == 20
    assert small.dollars < 0.25 * full.dollars_sync_uncached


def test_triage_never_drops_a_route_validation_could_keep():
    rng = np.random.default_rng(0)
    for _ in range(500):
        n = int(rng.integers(3, 15))
        tokens = [f"t{i}" for i in range(n)]
        ade = {t: float(v) for t, v in zip(tokens, rng.gamma(2.0, 0.4, n)) if rng.random() > 0.1}
        a = int(rng.integers(0, n))
        b = int(rng.integers(a, n))
        confirmed, _ = validate_route(tokens, [LabeledSegment(a, b, "x")], ade, 0.5)
        if confirmed:
            assert worth_sending(tokens, ade, 0.5)


def test_triage_leaves_the_test_split_alone(tmp_path):
    """A route the frozen planner drives evenly is triaged on trainval (validation could keep nothing of it) but
    sent on test, whose labels do not pass validation."""
    import dataclasses

    import pandas as pd

    from clap.labeling.plan import plan_labels

    route = _route(tmp_path)
    flat = {t: 0.3 for t in route.tokens}
    test = dataclasses.replace(route, route_id="log-a:test", split="test")

    class Keys:
        def request_key(self, r):
            return "key-" + r.route_id

    plan = plan_labels([route, test], Keys(), flat, 0.5, pd.DataFrame(columns=["route_id", "request_key", "outcome",
                                                                               "n_segments"]))
    assert plan.triaged == (route.route_id,) and plan.send == ("log-a:test",)


def test_the_kinematic_labeler_finds_a_stop_and_leaves_steady_driving_alone(tmp_path):
    labeler = KinematicLabeler(KinematicSettings(), PROMPT)
    assert labeler.segments(_route(tmp_path)) == ()  # steady 10 m/s, straight
    yaw = np.radians(np.arange(14) * 2.0)  # a steady bend: the rollout follows it
    assert labeler.segments(_route(tmp_path, heading=yaw)) == ()
    stop = np.array([10, 10, 10, 9, 7, 5, 3, 1, 0, 0, 0, 0, 0, 0], float)
    found = labeler.segments(_route(tmp_path, speed=stop))
    assert found and found[0].start_frame <= 2 and found[0].longitudinal == "stop_static"
    assert found[0].component == "yield_stop_high"  # the map has an intersection here
    assert found[0].uncertainty == "high"  # it cannot see the scene
    elsewhere = labeler.segments(_route(tmp_path, speed=stop, map_context=MapContext("no", "2", "residential")))
    assert elsewhere[0].longitudinal == "yield_agent"


def test_the_kinematic_labeler_calls_a_lane_change_a_nudge_out(tmp_path):
    labeler = KinematicLabeler(KinematicSettings(), PROMPT)
    i = np.arange(14, dtype=float)
    ramp = np.clip((i - 5) / 4, 0, 1)
    y = 3.5 * (0.5 - 0.5 * np.cos(np.pi * ramp))  # one lane to the left over frames 5-9
    x = 5.0 * i
    heading = np.arctan2(np.gradient(y), np.gradient(x))
    found = labeler.segments(_route(tmp_path, heading=heading, xy=np.stack([x, y], axis=1)))
    assert len(found) == 1 and found[0].lateral == "nudge_out" and found[0].longitudinal == "keep_speed"
    assert found[0].start_frame <= 4 <= found[0].end_frame
