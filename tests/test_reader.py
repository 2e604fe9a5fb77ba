"""Every quarantine reason of the reader: named file, frame and expectation; the rest goes through."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest

from clap.navsim.reader import read_log
from tests.navsim_fixtures import SPLIT, fixture_frames, pickled, write_fixture_log, write_raw

SOURCE = f"navsim_logs/{SPLIT}/log-a.pkl"


def _read(tmp_path, path):
    return read_log(path, tmp_path, SPLIT)


def _only_entry(result, action="dropped_frame"):
    assert len(result.quarantine) == 1, [q.reason for q in result.quarantine]
    entry = result.quarantine[0]
    assert entry.action == action
    assert entry.source == SOURCE
    return entry


def test_clean_log_reads_every_frame_without_quarantine(tmp_path):
    frames = fixture_frames(n=16)
    result = _read(tmp_path, write_fixture_log(tmp_path, frames))
    assert result.quarantine == []
    assert len(result.frames) == 16 and result.frames.format_version == "v1.1"
    assert result.frames.tokens == [f["token"] for f in frames]
    np.testing.assert_array_equal(result.frames.command, np.ones(16))
    assert result.frames.cam_paths["CAM_B0"][3] == frames[3]["cams"]["CAM_B0"]["data_path"]


@pytest.mark.parametrize("data, needle", [
    (b"", "cannot unpickle (EOFError"),
    (pickle.dumps(list(range(5)))[:-4], "cannot unpickle"),
    (b"\x00\x01garbage\xff" * 10, "cannot unpickle"),
])
def test_corrupt_or_truncated_pickle_quarantines_the_file(tmp_path, data, needle):
    result = _read(tmp_path, write_raw(tmp_path, "log-a", data))
    entry = _only_entry(result, "dropped_file")
    assert result.frames is None
    assert entry.reason.startswith(SOURCE) and needle in entry.reason
    assert "expected a NAVSIM log pickle" in entry.reason


def test_truncated_real_log_is_quarantined(tmp_path):
    path = write_fixture_log(tmp_path, fixture_frames(n=12))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    entry = _only_entry(_read(tmp_path, path), "dropped_file")
    assert "cannot unpickle" in entry.reason


def test_non_list_pickle_is_quarantined(tmp_path):
    entry = _only_entry(_read(tmp_path, write_raw(tmp_path, "log-a", pickled("just a string"))), "dropped_file")
    assert "top level is a str; expected a list of frame dicts" in entry.reason


def test_pickle_with_foreign_globals_is_refused_without_running_them(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned > /dev/null",))

    entry = _only_entry(_read(tmp_path, write_raw(tmp_path, "log-a", pickle.dumps([Evil()]))), "dropped_file")
    assert "is not allowed" in entry.reason


def test_openscene_v1_0_dict_of_scenes_is_flattened_in_time_order(tmp_path):
    frames = fixture_frames(n=14)
    write_fixture_log(tmp_path, frames)
    v10 = {"scene-b": frames[7:], "scene-a": frames[:7]}
    result = _read(tmp_path, write_raw(tmp_path, "log-a", pickled(v10)))
    assert result.quarantine == []
    assert result.frames.format_version == "v1.0"
    assert result.frames.tokens == [f["token"] for f in frames]


def test_missing_keys_drop_the_frame_and_name_them(tmp_path):
    frames = fixture_frames(n=14)
    token = frames[5]["token"]
    result = _read(tmp_path, write_fixture_log(tmp_path, frames, mutate=lambda f: (f[5].pop("cams"), f[5].pop("timestamp"))))
    entry = _only_entry(result)
    assert entry.frame_index == 5 and entry.token == token
    assert f"{SOURCE} frame 5 (token {token})" in entry.reason
    assert "missing keys ['cams', 'timestamp']" in entry.reason
    assert len(result.frames) == 13


def test_non_dict_frame_is_dropped(tmp_path):
    frames = fixture_frames(n=14)
    result = _read(tmp_path, write_fixture_log(tmp_path, frames, mutate=lambda f: f[:3] + [42] + f[3:]))
    entry = _only_entry(result)
    assert entry.frame_index == 3 and "frame is a int; expected a dict" in entry.reason
    assert len(result.frames) == 14


@pytest.mark.parametrize("key, value, needle", [
    ("ego2global_translation", np.array([np.nan, 1.0, 0.0]), "pose is not finite"),
    ("ego2global_rotation", np.array([np.inf, 0.0, 0.0, 0.0]), "pose is not finite"),
    ("ego2global_rotation", np.zeros(4), "has zero norm"),
    ("ego_dynamic_state", [np.nan, 0.0, 0.0, 0.0], "ego_dynamic_state"),
    ("driving_command", np.array([1, 1, 0, 0]), "is not one-hot"),
    ("ego2global_translation", np.zeros(2), "has shape (2,); expected (3,)"),
    ("timestamp", 1.5e15, "is not an integer"),
])
def test_bad_numbers_drop_the_frame(tmp_path, key, value, needle):
    frames = fixture_frames(n=14)
    frames[7][key] = value
    result = _read(tmp_path, write_fixture_log(tmp_path, frames))
    entry = _only_entry(result)
    assert entry.frame_index == 7 and needle in entry.reason and "expected" in entry.reason
    assert frames[7]["token"] not in result.frames.tokens and len(result.frames) == 13


def test_duplicate_and_decreasing_timestamps_are_dropped(tmp_path):
    frames = fixture_frames(n=14)
    frames[4]["timestamp"] = frames[3]["timestamp"]
    frames[9]["timestamp"] = frames[2]["timestamp"]
    result = _read(tmp_path, write_fixture_log(tmp_path, frames))
    reasons = {q.frame_index: q.reason for q in result.quarantine}
    assert set(reasons) == {4, 9}
    assert "duplicates the previous frame's" in reasons[4] and "(frame 3)" in reasons[4]
    assert "is before the previous frame's" in reasons[9]
    assert "expected strictly increasing timestamps" in reasons[9]
    assert np.all(np.diff(result.frames.timestamp_us) > 0)


def test_duplicate_token_is_dropped(tmp_path):
    frames = fixture_frames(n=14)
    frames[6]["token"] = frames[2]["token"]
    entry = _only_entry(_read(tmp_path, write_fixture_log(tmp_path, frames)))
    assert entry.frame_index == 6 and "duplicate token, first seen at frame 2" in entry.reason


def test_missing_image_keeps_the_pose_and_names_the_file(tmp_path):
    frames = fixture_frames(n=14)
    path = write_fixture_log(tmp_path, frames)
    rel = frames[8]["cams"]["CAM_L1"]["data_path"]
    (tmp_path / "sensor_blobs" / SPLIT / rel).unlink()
    result = _read(tmp_path, path)
    entry = _only_entry(result, "kept_pose_only")
    assert f"sensor_blobs/{SPLIT}/{rel}" in entry.reason and "frame 8" in entry.reason
    assert len(result.frames) == 14
    assert result.frames.missing_cameras[8] == ["CAM_L1"]
    assert all(m == [] for k, m in enumerate(result.frames.missing_cameras) if k != 8)


def test_a_log_without_any_sensor_folder_keeps_poses_of_every_frame(tmp_path):
    result = _read(tmp_path, write_fixture_log(tmp_path, fixture_frames(n=12), images=False))
    assert len(result.frames) == 12
    assert len(result.quarantine) == 12 and {q.action for q in result.quarantine} == {"kept_pose_only"}


@pytest.mark.parametrize("change, needle", [
    (lambda cams: cams.update(CAM_X9=dict(cams["CAM_F0"])), "unknown camera key(s) ['CAM_X9']"),
    (lambda cams: cams.pop("CAM_R2"), "missing camera key(s) ['CAM_R2']"),
    (lambda cams: cams.update(CAM_F1=cams.pop("CAM_F0")), "unknown camera key(s) ['CAM_F1'] and missing camera key(s) ['CAM_F0']"),
])
def test_camera_keys_must_be_exactly_the_eight(tmp_path, change, needle):
    frames = fixture_frames(n=14)
    path = write_fixture_log(tmp_path, frames, mutate=lambda f: change(f[2]["cams"]))
    entry = _only_entry(_read(tmp_path, path))
    assert entry.frame_index == 2 and needle in entry.reason and "expected exactly ['CAM_F0'" in entry.reason


def test_problems_in_several_frames_leave_the_others_intact(tmp_path):
    frames = fixture_frames(n=20)
    frames[1]["ego2global_translation"] = np.array([np.nan, 0, 0])
    del frames[10]["roadblock_ids"]
    result = _read(tmp_path, write_fixture_log(tmp_path, frames))
    assert [q.frame_index for q in result.quarantine] == [1, 10]
    assert len(result.frames) == 18


@pytest.mark.parametrize("key, value, needle", [
    ("ego2global_translation", ["a", "b", "c"], "non-numeric"),
    ("ego_dynamic_state", [None, 1.0, 2.0, 3.0], "non-numeric"),
    ("frame_idx", "7", "frame_idx '7' is not an integer"),
])
def test_non_numeric_fields_are_quarantined_not_fatal(tmp_path, key, value, needle):
    frames = fixture_frames(n=14)
    frames[4][key] = value
    entry = _only_entry(_read(tmp_path, write_fixture_log(tmp_path, frames)))
    assert entry.frame_index == 4 and needle in entry.reason


def test_v1_0_frames_without_token_or_timestamp_are_quarantined_not_lost(tmp_path):
    frames = fixture_frames(n=14)
    write_fixture_log(tmp_path, frames)
    broken = [dict(frames[0], token=None), dict(frames[1], timestamp="soon")]
    v10 = {"scene-a": frames[2:], "scene-b": broken}
    result = _read(tmp_path, write_raw(tmp_path, "log-a", pickled(v10)))
    assert result.n_raw_frames == 14 and len(result.frames) == 12
    assert len(result.quarantine) == 2
