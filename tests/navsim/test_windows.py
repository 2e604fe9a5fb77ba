"""Runs, samples and trajectories on straight and curved constant-speed drives."""

import math

import numpy as np
import pytest

from clap.navsim.sample import arc_poses
from clap.navsim.windows import heading_change, run_index, sample_mask, trajectories

US = 500_000


@pytest.mark.parametrize("origin", [(0.0, 0.0, 0.0), (1234.5, -987.0, 2.5), (-50.0, 40.0, -2.9)])
def test_straight_drive_future_is_speed_times_time_ahead(origin):
    speed = 7.0
    poses = arc_poses(20, origin, speed, 0.0)
    hist, fut = trajectories(poses, np.array([5, 11]))
    expected_future = np.column_stack([speed * 0.5 * np.arange(1, 9), np.zeros(8), np.zeros(8)])
    expected_history = np.column_stack([speed * 0.5 * np.arange(-3, 1), np.zeros(4), np.zeros(4)])
    for k in range(2):
        np.testing.assert_allclose(fut[k], expected_future, atol=1e-9)
        np.testing.assert_allclose(hist[k], expected_history, atol=1e-9)
    np.testing.assert_allclose(hist[:, -1], 0.0, atol=1e-12)


@pytest.mark.parametrize("origin", [(300.0, 200.0, 0.4), (-10.0, 5.0, 3.0)])
@pytest.mark.parametrize("yaw_rate", [0.2, -0.35])
def test_curved_drive_future_follows_the_circle_in_the_ego_frame(origin, yaw_rate):
    # On a circle of radius r = v / w, after time t the ego-frame offset is
    # (r sin(wt), r (1 - cos(wt))) with heading change wt, wherever the circle starts.
    speed = 9.0
    poses = arc_poses(30, origin, speed, yaw_rate)
    _, fut = trajectories(poses, np.array([10]))
    t = 0.5 * np.arange(1, 9)
    r = speed / yaw_rate
    expected = np.column_stack([r * np.sin(yaw_rate * t), r * (1 - np.cos(yaw_rate * t)), yaw_rate * t])
    np.testing.assert_allclose(fut[0], expected, atol=1e-9)


def test_runs_split_only_at_gaps_above_the_threshold():
    ts = np.array([0, 1, 2, 3, 5, 6, 7]) * US  # a 1.0 s gap between frames 3 and 4
    np.testing.assert_array_equal(run_index(ts, 0.75), [0, 0, 0, 0, 1, 1, 1])
    jitter = np.array([0, 500_000, 1_240_000, 1_740_000])  # 0.74 s stays in the run
    np.testing.assert_array_equal(run_index(jitter, 0.75), [0, 0, 0, 0])
    np.testing.assert_array_equal(run_index(np.array([0, 760_000]), 0.75), [0, 1])
    assert run_index(np.zeros(0, np.int64), 0.75).shape == (0,)


def test_sample_needs_three_earlier_and_eight_later_frames_in_its_run():
    runs = np.zeros(12, np.int32)
    mask = sample_mask(runs, np.ones(12, bool))
    assert mask.tolist() == [False] * 3 + [True] + [False] * 8
    runs = np.array([0] * 12 + [1] * 13, np.int32)
    mask = sample_mask(runs, np.ones(25, bool))
    assert np.flatnonzero(mask).tolist() == [3, 15, 16]


def test_a_gap_inside_the_window_makes_no_sample():
    ts = np.array(list(range(8)) + list(range(10, 20))) * US
    runs = run_index(ts, 0.75)
    mask = sample_mask(runs, np.ones(len(ts), bool))
    # run 0 has 8 frames: too short; run 1 has 10 frames: too short for 3 + 1 + 8 = 12
    assert not mask.any()


def test_a_frame_with_missing_cameras_is_no_sample_but_keeps_neighbours():
    runs = np.zeros(14, np.int32)
    cams = np.ones(14, bool)
    cams[4] = False
    mask = sample_mask(runs, cams)
    assert np.flatnonzero(mask).tolist() == [3, 5]


def test_heading_change_wraps_and_restarts_after_a_gap():
    heading = np.array([3.0, -3.0, -2.9, 0.0])
    runs = np.array([0, 0, 0, 1])
    hc = heading_change(heading, runs)
    assert math.isnan(hc[0]) and math.isnan(hc[3])
    assert hc[1] == pytest.approx(2 * math.pi - 6.0)
    assert hc[2] == pytest.approx(0.1)
