"""Every quarantine reason of the reader: named file, frame and expectation; the rest goes through."""

from __future__ import annotations

import io
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from clap.navsim.reader import read_log
from tests.fixtures.navsim_logs import SPLIT, fixture_frames, pickled, write_fixture_log, write_raw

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


# ------------------------------------------------------------------ hostile pickles and values
class _Call:
    """Pickles as ``fn(*args)``, then ``__setstate__(state)``: what a crafted file holds."""

    def __init__(self, fn, args, state=None):
        self.fn, self.args, self.state = fn, args, state


class _CallPickler(pickle.Pickler):
    def reducer_override(self, obj):
        if isinstance(obj, _Call):
            return (obj.fn, obj.args) if obj.state is None else (obj.fn, obj.args, obj.state)
        return NotImplemented


def _with_value(key, value) -> bytes:
    """The fixture log with frame 3's ``key`` set to ``value``, pickled."""
    frames = fixture_frames(n=14)
    frames[3][key] = value
    buf = io.BytesIO()
    _CallPickler(buf, protocol=4).dump(frames)
    return buf.getvalue()


def _numpy_helpers():
    import numpy._core.multiarray as multiarray
    import numpy._core.numeric as numeric

    return multiarray, numeric


def _crashing_pickles() -> dict[str, bytes]:
    multiarray, _ = _numpy_helpers()
    return {
        # an object array given fewer items than its shape: numpy leaves NULL pointers that its repr follows
        "object array": _with_value("ego2global_translation", _Call(
            multiarray._reconstruct, (np.ndarray, (0,), b"b"), (1, (3,), np.dtype("O"), False, [1.0, 2.0]))),
        # a string dtype whose state sets a negative item size, then a scalar of it
        "negative item size": _with_value("timestamp", _Call(multiarray.scalar, (
            _Call(np.dtype, ("S1", False, True), (3, "|", None, None, None, -5, 1, 0)), b"x" * 8))),
        # a datetime dtype given a state without its unit: numpy crashes applying it
        "datetime state": _with_value("timestamp", _Call(multiarray.scalar, (
            _Call(np.dtype, ("M8", False, True), (3, "<", None, None, None, 0, 0, 0)), b"x" * 8))),
    }


def read_crashing_pickles(root: str) -> None:
    """Run in a child process by the test below: each crafted log read, its outcome printed."""
    for name, data in _crashing_pickles().items():
        path = write_raw(Path(root), "log-a", data)
        result = read_log(path, Path(root), SPLIT)
        print(name, "|", [(q.action, q.reason) for q in result.quarantine], flush=True)


def test_numpy_pickles_that_crash_the_interpreter_are_refused(tmp_path):
    # in a child process: before the unpickler guarded numpy's constructors, each of these killed the interpreter
    # with SIGSEGV (numpy 2.4), which would take the test run with it
    code = f"from tests.navsim.test_reader import read_crashing_pickles; read_crashing_pickles({str(tmp_path)!r})"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[2])
    assert run.returncode == 0, f"the reader crashed (exit {run.returncode}): {run.stderr[-2000:]}"
    lines = dict(line.split(" | ", 1) for line in run.stdout.splitlines())
    assert "dropped_file" in lines["object array"] and "numpy dtype |O is not allowed" in lines["object array"]
    assert "dropped_file" in lines["negative item size"] and "|S1 given the state" in lines["negative item size"]
    assert "dropped_file" in lines["datetime state"] and "numpy dtype <M8 is not allowed" in lines["datetime state"]


def test_numpy_constructors_are_checked(tmp_path):
    multiarray, numeric = _numpy_helpers()
    cases = {
        # a structured dtype whose field lies past its item size: numpy reads memory outside the buffer
        "not allowed": _with_value("ego2global_translation", _Call(numeric._frombuffer, (
            b"x" * 24, _Call(np.dtype, ("V8", False, True), (3, "|", None, ("a",), {"a": (np.dtype("f8"), 100)},
                                                             8, 1, 0)), (3,), "C"))),
        # an array viewing another: a later state given to the viewed one frees the memory the view reads
        "_frombuffer of a": _with_value("ego2global_translation", _Call(numeric._frombuffer, (
            np.zeros(3), np.dtype("f8"), (3,), "C"))),
        # numpy.ndarray called directly: an uninitialised array, whatever memory held, as a pose
        "numpy.ndarray is not called": _with_value("ego2global_translation", _Call(np.ndarray, ((3,), "f8"))),
        # 800 MB asked for by a file of a few kB
        "needs more bytes than the file's": _with_value(
            "ego2global_translation", _Call(multiarray._reconstruct, (np.ndarray, (10**8,), "f8"))),
    }
    for needle, data in cases.items():
        entry = _only_entry(_read(tmp_path, write_raw(tmp_path, "log-a", data)), "dropped_file")
        assert needle in entry.reason and entry.reason.startswith(SOURCE), entry.reason


@pytest.mark.parametrize("key, value, needle", [
    ("ego2global_rotation", np.array([1e200, 0.0, 0.0, 0.0]), "has norm inf; expected a unit"),
    ("ego2global_translation", np.array([1e200, 0.0, 0.0]), "lies beyond 1e+08 m of the map's origin"),
    ("ego_dynamic_state", [1e300, 0.0, 0.0, 0.0], "exceeds 10000 in magnitude"),
    ("timestamp", 2**63, "lies outside 0..2^62"),
    ("timestamp", -1, "lies outside 0..2^62"),
    ("frame_idx", 2**64, "is negative or past int64"),
    ("roadblock_ids", ["1", 10**5000], "roadblock_ids[1] is"),
    ("scene_token", None, "scene_token None is not a string"),
])
def test_numbers_out_of_reach_drop_the_frame(tmp_path, key, value, needle):
    frames = fixture_frames(n=14)
    frames[7][key] = value
    entry = _only_entry(_read(tmp_path, write_fixture_log(tmp_path, frames)))
    assert entry.frame_index == 7 and needle in entry.reason, entry.reason


def test_camera_keys_of_mixed_types_are_named(tmp_path):
    frames = fixture_frames(n=14)
    path = write_fixture_log(tmp_path, frames, mutate=lambda f: f[2]["cams"].update({0: {}, "CAM_X": {}}))
    entry = _only_entry(_read(tmp_path, path))
    assert entry.frame_index == 2 and "unknown camera key(s) ['CAM_X', 0]" in entry.reason, entry.reason


def test_a_reason_quotes_a_huge_value_in_part(tmp_path):
    def mutate(frames):
        frames[4]["token"] = "t" * 100_000
        frames[5]["cams"]["CAM_F0"]["data_path"] = "log-a/CAM_F0/" + "d/" * 400 + "x.jpg"  # named, not written
        frames[6]["cams"]["CAM_F0"]["data_path"] = "log-a/CAM_F0/" + "d/" * 600 + "x.jpg"  # past MAX_PATH_BYTES

    result = _read(tmp_path, write_fixture_log(tmp_path, fixture_frames(n=14), mutate=mutate))
    assert [(q.frame_index, q.action) for q in result.quarantine] == [
        (4, "dropped_frame"), (5, "kept_pose_only"), (6, "dropped_frame")]
    assert all(len(q.reason) < 600 for q in result.quarantine), [len(q.reason) for q in result.quarantine]
    assert "(100000 characters)" in result.quarantine[0].reason
