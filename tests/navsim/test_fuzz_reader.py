"""Hostile NAVSIM logs through the ingestion of one log (clap.navsim.ingest.ingest_log, what the ingest task runs).

Property: whatever the pickle holds, ingesting it gives tables the catalog accepts, with every unusable frame
quarantined by a reason that names the file and the frame (and no frame lost without one), or refuses it with a
ClapError naming the file. No other exception, no crash, no path out of sensor_blobs, no number that is not finite.

Cases: a real log of the fixtures mutated (fields dropped, retyped, NaN, huge, negative, wrong shapes, hostile
strings and camera paths, frames replaced, duplicated, reordered, grouped as OpenScene v1.0 scenes), then pickled
and sometimes truncated or bit-flipped; random bytes; pickles that call globals, forbidden ones and the numpy
constructors the reader allows, with random arguments. benchmarks/fuzz.py runs the same properties longer.
"""

from __future__ import annotations

import copy
import hashlib
import io
import os
import pickle
import pickletools
import reprlib
import subprocess
import sys
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest
from hypothesis import given
from hypothesis import strategies as st

from clap.catalog_spec import CatalogSpec
from clap.errors import ClapError
from clap.navsim import CAMERAS
from clap.navsim.ingest import ingest_log
from clap.navsim.roadblocks import NavsimRouteStrategy
from clap.navsim.settings import IngestSettings
from tests.fixtures import fuzz_values as fv
from tests.fixtures.navsim_logs import fixture_frames, write_fixture_log

import data_catalog

SPLIT = "trainval"
LOG = "log-fuzz"
SOURCE = f"navsim_logs/{SPLIT}/{LOG}.pkl"
SETTINGS = IngestSettings(split=SPLIT)
STRATEGY = NavsimRouteStrategy()
SPEC = CatalogSpec.load(str(data_catalog.spec_path()))
MAX_REASON = 2000  # a reason names a value, it does not copy it


# ------------------------------------------------------------------ the cases
@dataclass(frozen=True)
class Call:
    """A pickled call of ``fn(*args)`` (then ``__setstate__(state)``), as a hostile file would hold it."""

    fn: object
    args: tuple
    state: object = None


class _Pickler(pickle.Pickler):
    def reducer_override(self, obj):
        if isinstance(obj, Call):
            return (obj.fn, obj.args) if obj.state is None else (obj.fn, obj.args, obj.state)
        return NotImplemented


class Case:
    """A log file's bytes and how they were made. Not a dataclass: hypothesis prints a dataclass field by field,
    and a failing case should print as this short line."""

    __slots__ = ("data", "how", "damaged")

    def __init__(self, data: bytes, how: str, damaged: bool = False) -> None:
        self.data, self.how = data, how
        self.damaged = damaged  # bytes no pickler wrote (cut, flipped, random): only these can hold a memo bomb

    def __repr__(self) -> str:
        return f"Case({self.how}; {len(self.data)} bytes, blake2b {hashlib.blake2b(self.data, digest_size=6).hexdigest()})"


def short(value: object) -> str:
    return _SHORT.repr(value)


_SHORT = reprlib.Repr()
_SHORT.maxlevel, _SHORT.maxstring, _SHORT.maxother = 3, 40, 40


def dumps(obj, protocol: int = 5) -> bytes:
    """``obj`` pickled, with every ``Call`` in it as the call it stands for."""
    buf = io.BytesIO()
    _Pickler(buf, protocol=protocol).dump(obj)
    return buf.getvalue()


def template() -> list[dict]:
    """13 frames: two samples, one route; every key of a NAVSIM v1.1 frame. A fresh copy each call (unpickled:
    ten times faster than copy.deepcopy)."""
    return pickle.loads(_TEMPLATE_BYTES)


_TEMPLATE = fixture_frames(name=LOG, n=13)
for _k, _frame in enumerate(_TEMPLATE):  # three objects in every frame, so that box by box edits have a target
    _frame["anns"] = {
        "gt_boxes": np.array([[8.0 + _k, 3.5, 0.75, 4.5, 1.9, 1.5, 0.0], [15.0, -2.0, 0.4, 0.5, 0.5, 0.8, 0.3],
                              [20.0, 1.0, 0.9, 0.6, 0.5, 1.75, 1.6]]),
        "gt_names": np.array(["vehicle", "traffic_cone", "pedestrian"]),
        "gt_velocity_3d": np.array([[10.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 1.2, 0.0]]),
        "instance_tokens": [f"inst{_k}-{j}" for j in range(3)], "track_tokens": ["car", "cone", "walker"]}
_TEMPLATE_BYTES = pickle.dumps(_TEMPLATE, protocol=5)


def prepare(root: Path) -> list[dict]:
    """The template's camera files under ``root``; the pickle itself is each case's."""
    frames = template()
    write_fixture_log(root, frames, name=LOG)
    return frames


ARRAY_KEYS = ("ego2global_translation", "ego2global_rotation", "ego_dynamic_state", "driving_command", "can_bus")
FRAME_KEYS = tuple(template()[0])


def _field_values(key: str) -> st.SearchStrategy:
    """Near misses for a field (its own kind of value, broken) and anything at all."""
    near = {
        "token": fv.TEXTS,
        "scene_token": fv.TEXTS,
        "map_location": fv.TEXTS,
        "log_name": fv.TEXTS,
        "lidar_path": st.one_of(st.sampled_from(fv.TRAVERSALS), fv.TEXTS),
        "timestamp": fv.INTS,
        "frame_idx": fv.INTS,
        "roadblock_ids": st.lists(st.one_of(fv.TEXTS, fv.INTS, fv.SMALL_VALUES), max_size=4),
    }.get(key)
    if key in ARRAY_KEYS:
        numbers = st.lists(st.one_of(fv.FLOATS, fv.INTS), min_size=2, max_size=5)
        near = st.one_of(numbers.map(np.array), numbers, fv.SMALL_ARRAYS)
    return st.one_of(near, fv.VALUES) if near is not None else fv.VALUES


FIELD_VALUES = {key: _field_values(key) for key in FRAME_KEYS}
N_TEMPLATE = len(_TEMPLATE)
_FRAME_INDEX = st.integers(0, N_TEMPLATE - 1)
_EDIT_KINDS = st.sampled_from(("drop", "set", "set", "element", "cam_path", "cam_path", "cam_entry", "cams", "frame",
                               "insert", "duplicate", "swap", "alias", "box", "box", "anns_key"))
ANN_KEYS = ("gt_boxes", "gt_names", "gt_velocity_3d", "instance_tokens", "track_tokens")
_CAM_PATHS = st.one_of(st.sampled_from(fv.TRAVERSALS), fv.TEXTS, fv.SMALL_VALUES)
_ELEMENT_VALUES = st.one_of(fv.FLOATS, st.sampled_from([1e200, -1e200, 1e12, -5.0, 2.0]))


@st.composite
def frame_edit(draw):
    i = draw(_FRAME_INDEX)
    kind = draw(_EDIT_KINDS)
    if kind == "drop":
        return (kind, i, draw(st.sampled_from(FRAME_KEYS)))
    if kind == "set":
        key = draw(st.sampled_from(FRAME_KEYS))
        return (kind, i, key, draw(FIELD_VALUES[key]))
    if kind == "element":
        return (kind, i, draw(st.sampled_from(ARRAY_KEYS[:4])), draw(st.integers(0, 3)), draw(_ELEMENT_VALUES))
    if kind == "cam_path":
        return (kind, i, draw(st.sampled_from(CAMERAS)), draw(_CAM_PATHS))
    if kind == "cam_entry":
        return (kind, i, draw(st.sampled_from(CAMERAS + ("CAM_X9",))), draw(fv.VALUES))
    if kind == "box":  # one number or entry of one box
        key = draw(st.sampled_from(ANN_KEYS))
        value = draw(st.one_of(_ELEMENT_VALUES, fv.VALUES)) if key in ("gt_boxes", "gt_velocity_3d") else draw(
            st.one_of(fv.TEXTS, fv.VALUES, st.sampled_from(("vehicle", "car", "cone", ""))))
        return (kind, i, key, draw(st.integers(0, 3)), draw(st.integers(0, 6)), value)
    if kind == "anns_key":  # one part of anns replaced or dropped
        return (kind, i, draw(st.sampled_from(ANN_KEYS)), draw(st.one_of(fv.VALUES, fv.SMALL_ARRAYS)))
    if kind in ("cams", "frame", "insert"):
        return (kind, i, draw(fv.VALUES))
    return (kind, i, draw(_FRAME_INDEX))


def apply_edit(frames: list, edit: tuple) -> None:
    kind, i = edit[0], edit[1]
    frame = frames[i] if i < len(frames) else None
    if kind in ("drop", "set", "element", "cam_path", "cam_entry", "cams", "box", "anns_key") and not isinstance(frame, dict):
        return
    if kind in ("box", "anns_key"):
        anns = frame.get("anns")
        if not isinstance(anns, dict):
            return
        key = edit[2]
        if kind == "anns_key":
            if edit[3] is None:  # None drops the part
                anns.pop(key, None)
            else:
                anns[key] = edit[3]
            return
        part, row, col, value = anns.get(key), edit[3], edit[4], edit[5]
        if isinstance(part, np.ndarray) and part.ndim == 2 and part.dtype.kind == "f" and row < len(part):
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                part = part.copy()
                part[row, col % part.shape[1]] = value
                anns[key] = part
        elif isinstance(part, (list, np.ndarray)) and np.ndim(part) == 1 and row < len(part):
            part = list(part)
            part[row] = value
            anns[key] = part
        return
    if kind == "drop":
        frame.pop(edit[2], None)
    elif kind == "set":
        frame[edit[2]] = edit[3]
    elif kind == "element":
        value = np.array(frame.get(edit[2]), dtype=np.float64, copy=True) if edit[2] in frame else None
        if value is not None and value.ndim == 1 and edit[3] < len(value):
            value[edit[3]] = edit[4]
            frame[edit[2]] = value
    elif kind == "cam_path":
        cams = frame.get("cams")
        if isinstance(cams, dict) and isinstance(cams.get(edit[2]), dict):
            cams[edit[2]]["data_path"] = edit[3]
    elif kind == "cam_entry":
        if isinstance(frame.get("cams"), dict):
            frame["cams"][edit[2]] = edit[3]
    elif kind == "cams":
        frame["cams"] = edit[2]
    elif kind == "frame":
        frames[i] = edit[2]
    elif kind == "insert":
        frames.insert(i, edit[2])
    elif kind == "duplicate":
        frames.insert(edit[2], copy.deepcopy(frames[i]))
    elif kind == "swap":
        frames[i], frames[edit[2]] = frames[edit[2]], frames[i]
    elif kind == "alias":  # the same dict twice: the pickle's memo shares it
        frames[edit[2]] = frames[i]


_OTHER_TOP = st.one_of(fv.VALUES, st.lists(fv.VALUES, max_size=4))


@st.composite
def top_level(draw, frames: list):
    """The payload: the frame list, OpenScene v1.0 scenes of it, or something else entirely."""
    kind = draw(st.sampled_from(("list", "list", "list", "scenes", "other")))
    if kind == "list":
        return frames
    if kind == "scenes":
        cuts = sorted(draw(st.lists(st.integers(0, len(frames)), max_size=3)))
        pieces = [frames[a:b] for a, b in zip([0, *cuts], [*cuts, len(frames)])]
        keys = draw(st.lists(st.one_of(fv.SHORT_TEXTS, fv.INTS), min_size=len(pieces), max_size=len(pieces),
                             unique=True))
        scenes = dict(zip(keys, pieces))
        if draw(st.booleans()):  # one scene that is not a list of frames
            scenes[draw(fv.SHORT_TEXTS)] = draw(fv.VALUES)
        return scenes
    return draw(_OTHER_TOP)


@st.composite
def byte_damage(draw, data: bytes) -> bytes:
    kind = draw(st.sampled_from(("none", "none", "none", "truncate", "flip", "splice")))
    if kind == "truncate":
        return data[: draw(st.integers(0, len(data)))]
    if kind == "flip":
        out = bytearray(data)
        for _ in range(draw(st.integers(1, 4))):
            k = draw(st.integers(0, len(out) - 1))
            out[k] = draw(st.integers(0, 255))
        return bytes(out)
    if kind == "splice":
        k = draw(st.integers(0, len(data)))
        return data[:k] + draw(st.binary(max_size=12)) + data[k + draw(st.integers(0, 12)):]
    return data


_EDITS = st.lists(frame_edit(), min_size=1, max_size=3)


@st.composite
def mutated_logs(draw) -> Case:
    frames = template()
    edits = draw(_EDITS)
    for edit in edits:
        apply_edit(frames, edit)
    payload = draw(top_level(frames))
    protocol = draw(st.sampled_from((4, 5, 5, 3, 2)))
    try:
        data = pickle.dumps(payload, protocol=protocol)
    except (pickle.PicklingError, TypeError, ValueError, RecursionError):
        data = b""  # not representable as a pickle: an empty file, which is a case too
    damaged = draw(byte_damage(data))
    top = "frame list" if payload is frames else f"top level {short(payload)}"
    return Case(damaged, f"edits {short(edits)}, {top}, protocol {protocol}"
                + ("" if damaged == data else f", bytes damaged ({len(data)} -> {len(damaged)})"), damaged != data)


# Globals a log must never call; the arguments are harmless, in case one ran.
FORBIDDEN = (
    Call(os.system, ("true",)), Call(eval, ("0",)), Call(exec, ("pass",)), Call(getattr, (Call(__import__, ("os",)), "getcwd")),
    Call(subprocess.check_output, (["true"],)), Call(__import__, ("os",)), Call(open, (os.devnull,)),
    Call(np.load, (os.devnull,)), Call(pickle.loads, (b"N.",)), Call(sys.exit, (0,)),
)


def _numpy_core():
    import numpy._core.multiarray as multiarray
    import numpy._core.numeric as numeric

    return multiarray, numeric


_MULTIARRAY, _NUMERIC = _numpy_core()
_DTYPES = (np.dtype("f8"), np.dtype("O"), np.dtype("<U2"), np.dtype("V8"), np.dtype([("a", "f8"), ("b", "O")]),
           np.dtype("i1"), np.dtype("M8[s]"), np.dtype("c16"))
_SMALL_SHAPES = st.lists(st.integers(-2, 6), max_size=3).map(tuple)


def _array_state() -> st.SearchStrategy:
    """ndarray.__setstate__ arguments: (version, shape, dtype, is_fortran, raw data) with every part wrong."""
    raw = st.one_of(st.binary(max_size=64), st.lists(st.one_of(st.integers(), fv.SHORT_TEXTS), max_size=8),
                    fv.SMALL_VALUES)
    return st.one_of(st.tuples(st.sampled_from((1, 0, 2, -1)), _SMALL_SHAPES, st.sampled_from(_DTYPES),
                               st.booleans(), raw), fv.SMALL_VALUES)


def allowed_calls() -> st.SearchStrategy[Call]:
    """The numpy constructors the restricted unpickler admits, with random arguments and states."""
    dtype_spec = st.one_of(st.sampled_from(("f8", "O", "O8", "V8", "<U5", "i4", "M8", "S0", "b1", "V0")), fv.SHORT_TEXTS,
                           fv.INTS)
    return st.one_of(
        st.builds(Call, st.just(_MULTIARRAY._reconstruct),
                  st.tuples(st.sampled_from((np.ndarray, np.int64, 5, "x")), _SMALL_SHAPES,
                            st.sampled_from((b"b", "O", "f8", b"", 3, None))),
                  st.one_of(st.none(), _array_state())),
        st.builds(Call, st.just(np.dtype), st.tuples(dtype_spec, st.booleans(), st.booleans()),
                  st.one_of(st.none(), st.tuples(st.just(3), st.sampled_from(("<", ">", "|", "x")), fv.SMALL_VALUES,
                                                 fv.SMALL_VALUES, fv.SMALL_VALUES, fv.INTS, fv.INTS, fv.INTS))),
        st.builds(Call, st.just(_MULTIARRAY.scalar), st.tuples(st.sampled_from(_DTYPES), st.binary(max_size=24))),
        st.builds(Call, st.just(_NUMERIC._frombuffer),
                  st.tuples(st.binary(max_size=48), st.sampled_from(_DTYPES), _SMALL_SHAPES,
                            st.sampled_from(("C", "F", "X")))),
        st.builds(Call, st.just(np.ndarray), st.tuples(_SMALL_SHAPES, st.sampled_from(_DTYPES))),
        st.builds(Call, st.just(OrderedDict), st.tuples(fv.SMALL_VALUES)),
    )


ALLOWED_CALLS = allowed_calls()


def _raw_global(module: str, name: str, args: tuple) -> bytes:
    """GLOBAL module.name, called on args: what any tool can write, whether or not the module exists here."""
    body = pickle.dumps(args, protocol=2)[2:-1]  # the tuple's opcodes without PROTO and STOP
    return b"\x80\x02c" + module.encode() + b"\n" + name.encode() + b"\n" + body + b"R."


_GLOBAL_NAMES = st.text(st.characters(min_codepoint=33, max_codepoint=126), min_size=1, max_size=12)
_GLOBAL_MODULES = st.one_of(st.sampled_from(("os", "posix", "builtins", "subprocess", "numpy", "numpy.core.multiarray",
                                             "numpy._core.multiarray", "collections", "__main__", "pickle")),
                            _GLOBAL_NAMES)
_HOSTILE_KINDS = st.sampled_from(("bytes", "opcodes", "forbidden", "forbidden_in_frame", "allowed_in_frame",
                                  "allowed_top", "raw_global"))
_IN_FRAME_KEYS = st.sampled_from(ARRAY_KEYS + ("token", "timestamp", "cams", "roadblock_ids"))


@st.composite
def hostile_pickles(draw) -> Case:
    kind = draw(_HOSTILE_KINDS)
    if kind == "bytes":
        return Case(draw(st.binary(max_size=256)), "random bytes", damaged=True)
    if kind == "opcodes":  # a protocol header, then noise
        return Case(bytes([0x80, draw(st.integers(0, 6))]) + draw(st.binary(max_size=128)), "header and noise",
                    damaged=True)
    if kind == "raw_global":
        m, n = draw(_GLOBAL_MODULES), draw(_GLOBAL_NAMES)
        return Case(_raw_global(m, n, ("true",)), f"GLOBAL {m}.{n}('true')")
    frames = template()
    if kind in ("forbidden", "allowed_top"):
        call = draw(st.sampled_from(FORBIDDEN)) if kind == "forbidden" else draw(ALLOWED_CALLS)
        return Case(dumps(call), f"top level {short(call)}")
    call = draw(st.sampled_from(FORBIDDEN)) if kind == "forbidden_in_frame" else draw(ALLOWED_CALLS)
    i, key = draw(_FRAME_INDEX), draw(_IN_FRAME_KEYS)
    frames[i][key] = call
    return Case(dumps(frames), f"frame {i} {key} = {short(call)}")


# ------------------------------------------------------------------ the property
def _check_tables(tables) -> None:
    for name, table in tables.items().items():
        spec = SPEC.get(name)
        assert table.schema.names == list(spec.column_names), (name, table.schema.names)
        for column in spec.columns:
            if not column.nullable:
                assert table.column(column.name).null_count == 0, (name, column.name)
        table.cast(spec.schema)  # the commit casts to the declared types


def _finite(column: pa.ChunkedArray, nan_is_null: bool = False) -> bool:
    values = column.combine_chunks()
    while pa.types.is_list(values.type):
        values = pc.list_flatten(values)
    array = values.to_numpy(zero_copy_only=False)
    if nan_is_null:  # heading_change: NaN where a run starts, stored as null
        array = array[~np.isnan(array)]
    return bool(np.isfinite(array).all())


def memo_bomb(data: bytes) -> bool:
    """Whether the bytes name a memo slot past the file's length (PUT, BINPUT, LONG_BINPUT) before they fail to
    parse. CPython's unpickler grows its memo array to twice the largest slot and zero-fills it: 16 bytes per
    slot, 1 GB for slot 2^26, from an 8-byte file. No pickler writes such a slot (protocols 4 and 5 never write
    these opcodes), a flipped byte can; the reader cannot refuse one without parsing the file twice, so these
    cases are counted and left out (docs/ingestion.md, Limits)."""
    try:
        for op, arg, _ in pickletools.genops(data):
            if op.name in ("PUT", "BINPUT", "LONG_BINPUT") and int(arg) > len(data):
                return True
    except Exception:  # the real unpickler stops at the same place
        pass
    return False


def check_log(root: Path, case: Case) -> str:
    """Ingest the case's bytes as a log under ``root``; the outcome's name, or an AssertionError saying what broke."""
    if case.damaged and memo_bomb(case.data):
        return "memo bomb (left out)"
    path = root / "navsim_logs" / SPLIT / f"{LOG}.pkl"
    path.write_bytes(case.data)
    try:
        tables = ingest_log(path, root, SETTINGS, STRATEGY)
    except ClapError as exc:
        message = str(exc)
        assert SOURCE in message and "\n" not in message and len(message) < MAX_REASON, message[:500]
        return "refused"
    _check_tables(tables)
    quarantine = tables.quarantine.to_pylist()
    for q in quarantine:
        assert q["source"] == SOURCE and q["reason"].startswith(SOURCE), q["reason"][:300]
        assert len(q["reason"]) < MAX_REASON, f"a reason of {len(q['reason'])} characters: {q['reason'][:300]}"
        if q["frame_index"] is not None:
            assert 0 <= q["frame_index"] < tables.n_raw_frames
            assert q["reason"].startswith(f"{SOURCE} frame {q['frame_index']}"), q["reason"][:300]
    actions = [q["action"] for q in quarantine]
    if "dropped_file" in actions:
        assert actions == ["dropped_file"] and tables.frames.num_rows == 0
        return "dropped_file"
    # nothing lost without a reason: every raw frame is a row in frames or a dropped_frame row
    assert tables.frames.num_rows + actions.count("dropped_frame") == tables.n_raw_frames, (
        tables.frames.num_rows, actions, tables.n_raw_frames)
    frames = tables.frames
    for cam in CAMERAS:
        for p in frames.column(cam.lower()).to_pylist():
            assert not p.startswith("/") and ".." not in p.split("/"), f"{cam} path {p[:200]!r} left sensor_blobs"
    for p in frames.column("lidar_path").to_pylist():
        assert p is None or (not p.startswith("/") and ".." not in p.split("/")), f"lidar path {p[:200]!r}"
    for name in ("x", "y", "heading", "vx", "vy", "ax", "ay", "speed", "heading_change"):
        assert _finite(frames.column(name), name == "heading_change"), f"frames.{name}: a number that is not finite"
    for name in ("history", "future"):
        assert _finite(tables.samples.column(name)), f"samples.{name}: a number that is not finite"
    ann = tables.annotations
    for name in ("boxes", "velocities"):
        assert _finite(ann.column(name)), f"annotations.{name}: a number that is not finite"
    for row in ann.select(["n_boxes", "names", "track_tokens", "instance_tokens", "boxes", "velocities"]).to_pylist():
        assert {len(row[k]) for k in ("names", "track_tokens", "instance_tokens", "boxes", "velocities")} == {row["n_boxes"]}
        assert all(len(b) == 7 for b in row["boxes"]) and all(len(v) == 3 for v in row["velocities"])
        assert len(set(row["track_tokens"])) == row["n_boxes"], "two boxes of one object in a frame"
    assert set(ann.column("token").to_pylist()) <= set(frames.column("token").to_pylist())
    return "ingested" if not quarantine else "quarantined"


# ------------------------------------------------------------------ the tests
@pytest.fixture(scope="module")
def log_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fuzz-log")
    prepare(root)
    return root


def test_the_template_log_ingests_clean(log_root):
    assert check_log(log_root, Case(dumps(template()), "the template")) == "ingested"


@fv.fuzz_settings()
@given(case=mutated_logs())
def test_mutated_logs_are_ingested_with_their_bad_frames_quarantined(log_root, case):
    check_log(log_root, case)


@fv.fuzz_settings()
@given(case=hostile_pickles())
def test_random_and_hostile_pickles_are_refused_by_name(log_root, case):
    check_log(log_root, case)
