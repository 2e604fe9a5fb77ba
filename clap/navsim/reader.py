"""Read one NAVSIM log pickle into validated, columnar frame metadata.

Metadata only: camera files are checked for existence through one directory
listing per camera folder, never opened. Every problem becomes a
``QuarantineEntry`` that names the file, the frame and what was expected; the
frames that pass go on. Format: docs/ingestion.md (NAVSIM v1.1 flat list of
frame dicts; the older OpenScene v1.0 dict of scenes is read by flattening).

A log is untrusted input: the unpickler admits only containers and plain numpy
arrays, every path it names must stay under sensor_blobs/<split>, every string
must be storable (UTF-8) and every number finite and within reach of a map, and
a reason quotes a value only in part, whatever its size.
"""

from __future__ import annotations

import io
import os
import pickle
import reprlib
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clap.errors import InputFormatError
from clap.gcpause import gc_paused
from clap.navsim import CAMERAS
from clap.navsim.annotations import FrameScene, read_scene

CAMERA_SET = frozenset(CAMERAS)
REQUIRED_KEYS = frozenset(
    {
        "token",
        "frame_idx",
        "timestamp",
        "log_name",
        "scene_token",
        "map_location",
        "roadblock_ids",
        "ego2global_translation",
        "ego2global_rotation",
        "ego_dynamic_state",
        "driving_command",
        "cams",
    }
)

# Bounds a frame's numbers must keep: far past any map or vehicle, and small enough that the poses, windows and
# speeds computed from them stay finite (a squared coordinate of 1e200 overflows).
MAX_COORDINATE_M = 1e8  # 2.5 times the Earth's circumference, from the map's origin
MAX_DYNAMIC = 1e4  # m/s and m/s^2 in ego_dynamic_state
QUATERNION_NORM = (1e-6, 1e6)  # a rotation is normalised on use; outside this it is no rotation
MAX_TIMESTAMP_US = 2**62  # Unix microseconds (year 148,000): differences of two stay inside int64
MAX_TOKEN = 256  # characters of a token (NAVSIM's are 16 hex)
MAX_PATH_BYTES = 1024  # a sensor path, as the file system takes it: 255 bytes a name
MAX_NAME_BYTES = 255

# A log pickle holds plain containers, numpy arrays and numpy scalars. Loading anything else would run code named by
# the file, so the default loader refuses it. numpy's own constructors are guarded too, because numpy trusts its
# pickles, and crafted ones crashed the interpreter (numpy 2.4, SIGSEGV): an object array given fewer items than its
# shape; a string dtype whose state sets a negative item size; random dtype states; an array viewing another whose
# state is then replaced (a use after free). Hence:
# - only numeric, boolean and string dtypes (no object, structured or datetime ones);
# - the file never holds a dtype object: ``numpy.dtype`` gives a ``_DtypeProxy``, whose state must be the one numpy
#   writes for that dtype (any byte order), and the array and scalar constructors below take the dtype from it.
#   numpy's own ``ndarray.__setstate__`` needs a real dtype, so a pickle cannot call it; arrays of protocols 0-4
#   are ``_PickledArray``\ s, whose ``__setstate__`` takes the proxy's dtype;
# - an array's buffer is bytes or a bytearray, never another array; no array asks for more bytes than the file has;
#   ``numpy.ndarray`` itself is never called.
_DTYPE_KINDS = frozenset("biufcSU")
_BYTE_ORDERS = ("<", ">", "|", "=")
_MULTIARRAY = ("numpy.core.multiarray", "numpy._core.multiarray")
_NUMERIC = ("numpy.core.numeric", "numpy._core.numeric")


def _dtype_problem(dtype: np.dtype) -> str | None:
    """Why a dtype from a log must not be used, or None."""
    if dtype.kind not in _DTYPE_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        return (f"numpy dtype {_clip(dtype.str, 40)} is not allowed; expected numbers, booleans or strings (object, "
                "structured and datetime arrays cannot be checked)")
    if dtype.itemsize <= 0:
        return f"numpy dtype {_clip(dtype.str, 40)} has no size"
    return None


try:  # numpy's own pickle helpers: numpy._core in numpy 2, numpy.core in numpy 1
    from numpy._core.multiarray import _reconstruct as _RECONSTRUCT
    from numpy._core.multiarray import scalar as _SCALAR
    from numpy._core.numeric import _frombuffer as _FROMBUFFER
except ImportError:  # pragma: no cover (numpy 1)
    from numpy.core.multiarray import _reconstruct as _RECONSTRUCT
    from numpy.core.multiarray import scalar as _SCALAR
    from numpy.core.numeric import _frombuffer as _FROMBUFFER


class _DtypeProxy:
    """A dtype as a log's pickle holds it. numpy applies whatever state a pickle gives a dtype; this takes only the
    state numpy writes for it, in any byte order."""

    __slots__ = ("dtype", "_made")

    def __init__(self, dtype: np.dtype) -> None:
        self.dtype = self._made = dtype

    def __setstate__(self, state: Any) -> None:
        expected = self._made.__reduce__()[2]
        same = (isinstance(state, tuple) and len(state) == len(expected) and state[1] in _BYTE_ORDERS
                and all(type(a) is type(b) and a == b for k, (a, b) in enumerate(zip(state, expected)) if k != 1))
        if not same:
            raise pickle.UnpicklingError(f"numpy dtype {self._made.str} given the state {_show(state)}; expected "
                                         f"{expected!r} in any byte order")
        self.dtype = self._made if state[1] == expected[1] else self._made.newbyteorder(state[1])


def _dtype_of(value: Any) -> np.dtype:
    if type(value) is _DtypeProxy:
        return value.dtype
    raise pickle.UnpicklingError(f"{_show(value)} is not a dtype the file made with numpy.dtype")


class _PickledArray(np.ndarray):
    """An array of a protocol 0-4 pickle: ``_reconstruct`` makes it empty, then its state gives its shape, dtype and
    data. numpy checks the data against the (checked) dtype."""

    def __setstate__(self, state: Any, _set: Any = np.ndarray.__setstate__) -> None:  # once per array: kept lean
        if type(state) is not tuple or len(state) != 5 or type(state[2]) is not _DtypeProxy:
            raise pickle.UnpicklingError(f"an array's state is {_show(state)}; expected (version, shape, dtype "
                                         "made by numpy.dtype, fortran order, data)")
        _set(self, (state[0], state[1], state[2].dtype, state[3], state[4]))


class _Guard:
    """A numpy constructor as the unpickler hands it out, checking its arguments (one Python call per array: these
    run for every array of a log). It refuses a state: a pickle's BUILD on it would otherwise set its attributes."""

    __slots__ = ("_loader", "_name")

    def __init__(self, loader: "_NumpyOnlyUnpickler", name: str) -> None:
        self._loader, self._name = loader, name

    def __setstate__(self, state: Any) -> None:
        raise pickle.UnpicklingError(f"{self._name} takes no state")


class _NoCall(_Guard):
    __slots__ = ()

    def __call__(self, *args: Any) -> Any:
        raise pickle.UnpicklingError("numpy.ndarray is not called by a log's pickle (arrays are rebuilt by "
                                     "_reconstruct or _frombuffer)")


class _Dtype(_Guard):
    __slots__ = ()

    def __call__(self, *args: Any) -> _DtypeProxy:
        dtype = np.dtype(*args)
        problem = _dtype_problem(dtype)
        if problem:
            raise pickle.UnpicklingError(problem)
        return _DtypeProxy(dtype)


class _Reconstruct(_Guard):
    __slots__ = ()

    def __call__(self, subtype: Any, shape: Any, typecode: Any) -> np.ndarray:
        if subtype is not self._loader.ndarray:
            raise pickle.UnpicklingError(f"_reconstruct of {_show(subtype)}; only numpy.ndarray is allowed")
        if shape == (0,) and typecode == b"b":  # how numpy pickles every array: its data follows in its state
            return _RECONSTRUCT(_PickledArray, shape, typecode)
        dtype = _dtype_of(typecode) if type(typecode) is _DtypeProxy else np.dtype(typecode)
        problem = _dtype_problem(dtype)
        if problem:
            raise pickle.UnpicklingError(problem)
        count = 1
        for d in shape if isinstance(shape, tuple) else (shape,):
            if not isinstance(d, int) or d < 0:
                raise pickle.UnpicklingError(f"_reconstruct shape {_show(shape)}; expected non-negative integers")
            count *= d
        if count * dtype.itemsize > self._loader.size:
            raise pickle.UnpicklingError(f"an array of shape {_show(shape)} needs more bytes than the file's "
                                         f"{self._loader.size}")
        return _RECONSTRUCT(_PickledArray, shape, dtype)


class _Scalar(_Guard):
    __slots__ = ()

    def __call__(self, dtype: Any, data: Any = None) -> Any:
        dtype = _dtype_of(dtype)
        if not isinstance(data, bytes) or len(data) != dtype.itemsize:
            raise pickle.UnpicklingError(f"a numpy {dtype.str} scalar needs {dtype.itemsize} bytes, got {_show(data)}")
        return _SCALAR(dtype, data)


class _Frombuffer(_Guard):
    __slots__ = ()

    def __call__(self, buf: Any, dtype: Any, *rest: Any) -> np.ndarray:
        if type(buf) is not bytes and type(buf) is not bytearray:  # an array viewing another array: see above
            raise pickle.UnpicklingError(f"_frombuffer of a {type(buf).__name__}; expected bytes")
        return _FROMBUFFER(buf, _dtype_of(dtype), *rest)


class _NumpyOnlyUnpickler(pickle.Unpickler):
    def __init__(self, file: io.BytesIO, size: int) -> None:
        super().__init__(file)
        self.size = size  # bytes in the file: an array's data comes from the file, so it is never larger
        self.ndarray = _NoCall(self, "numpy.ndarray")
        self._globals: dict[tuple[str, str], Any] = {
            ("numpy", "ndarray"): self.ndarray,
            ("numpy", "dtype"): _Dtype(self, "numpy.dtype"),
            ("collections", "OrderedDict"): OrderedDict,
        }
        for module in _MULTIARRAY:
            self._globals[(module, "_reconstruct")] = _Reconstruct(self, f"{module}._reconstruct")
            self._globals[(module, "scalar")] = _Scalar(self, f"{module}.scalar")
        for module in _NUMERIC:
            self._globals[(module, "_frombuffer")] = _Frombuffer(self, f"{module}._frombuffer")

    def find_class(self, module: str, name: str) -> Any:
        found = self._globals.get((module, name))
        if found is None:
            raise pickle.UnpicklingError(f"global {_clip(str(module), 60)}.{_clip(str(name), 60)} is not allowed "
                                         "(a NAVSIM log holds only containers and numpy arrays)")
        return found


class _ShortRepr(reprlib.Repr):
    """reprlib's bounded repr, with numpy arrays by shape and dtype only (numpy's own repr reads every element)."""

    def __init__(self) -> None:
        super().__init__()
        self.maxlevel, self.maxstring, self.maxother, self.maxlong = 3, 60, 60, 40
        self.maxlist = self.maxtuple = self.maxdict = self.maxset = self.maxfrozenset = 6

    def repr_str(self, x: str, level: int) -> str:
        return repr(x) if len(x) <= self.maxstring else f"{x[:self.maxstring]!r}... ({len(x)} characters)"

    def repr_ndarray(self, x: np.ndarray, level: int) -> str:
        return f"array(shape {x.shape}, dtype {x.dtype.str})"

    def repr_OrderedDict(self, x: OrderedDict, level: int) -> str:  # noqa: N802 (reprlib dispatches by type name)
        return self.repr_dict(x, level)


_SHORT = _ShortRepr()


def _show(value: Any) -> str:
    """A value for a reason: its repr, cut short, on one line, storable as UTF-8."""
    try:
        text = _SHORT.repr(value)
    except Exception as exc:  # a value whose repr fails is still named by its type
        text = f"<{type(value).__name__}: repr failed with {type(exc).__name__}>"
    return _clip(text, 160)


def _clip(text: str, limit: int = 120) -> str:
    """``text`` cut to ``limit`` characters, with control characters and lone surrogates escaped."""
    head = text[:limit]
    if not head.isprintable():
        head = "".join(c if c.isprintable() else repr(c)[1:-1] for c in head)
    return head if len(text) <= limit else f"{head}... ({len(text)} characters)"


def _storable(text: str) -> bool:
    """Whether the catalog can store ``text``: UTF-8 has no lone surrogates."""
    if text.isascii():
        return True
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _path_problem(path: Any) -> str | None:
    """Why ``path`` does not name a file under sensor_blobs/<split>, or None. Lexical: symbolic links inside the
    folder are the operator's (a view links whole log folders, clap/navsim/view.py) and are followed."""
    if isinstance(path, str) and path.isascii() and len(path) <= MAX_NAME_BYTES and ".." not in path \
            and "\x00" not in path and path and path[0] != "/":
        return None  # the usual short relative path, decided by four scans of a short string
    if not isinstance(path, str) or not path:
        return f"is {_show(path)}"
    if "\x00" in path or not _storable(path):
        return f"{_show(path)} holds a NUL byte or a character UTF-8 cannot encode"
    parts = path.split("/")
    if len(path.encode()) > MAX_PATH_BYTES or any(len(p.encode()) > MAX_NAME_BYTES for p in parts):
        return f"{_show(path)} is longer than a file system takes"
    if path.startswith("/"):
        return f"{_show(path)} is absolute"
    if ".." in parts:
        return f"{_show(path)} climbs out of the folder with '..'"
    return None


@dataclass(frozen=True, slots=True)
class QuarantineEntry:
    source: str  # path relative to the NAVSIM root
    action: str  # dropped_file | dropped_frame | kept_pose_only | dropped_box | dropped_annotations
    reason: str
    log_name: str | None = None
    frame_index: int | None = None  # position in the pickle's frame list
    token: str | None = None


@dataclass(frozen=True, slots=True)
class LogFrames:
    """The usable frames of one log in time order; every array has length N."""

    source: str
    log_name: str
    split: str
    format_version: str  # "v1.1" or "v1.0"
    frame_index: np.ndarray  # (N,) int64, position in the pickle
    tokens: list[str]
    scene_tokens: list[str]
    frame_idx: np.ndarray  # (N,) int64
    timestamp_us: np.ndarray  # (N,) int64
    map_location: list[str]
    roadblock_ids: list[list[str]]
    translation: np.ndarray  # (N, 3) global x, y, z; metres
    rotation: np.ndarray  # (N, 4) w, x, y, z
    dynamic: np.ndarray  # (N, 4) vx, vy, ax, ay; ego frame
    command: np.ndarray  # (N,) int32: 0 left, 1 straight, 2 right, 3 unknown
    cam_paths: dict[str, list[str]]  # camera -> data_path per frame, relative to sensor_blobs/<split>
    lidar_paths: list[str | None]
    missing_cameras: list[list[str]]
    scenes: list[FrameScene | None]  # the annotated boxes; None where the frame carries no usable anns

    def __post_init__(self) -> None:
        n = len(self.tokens)
        if len(self.scenes) != n:
            raise ValueError(f"scenes must have length {n}")
        for name in ("frame_index", "frame_idx", "timestamp_us", "command"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"{name} must have shape ({n},)")
        for name, width in (("translation", 3), ("rotation", 4), ("dynamic", 4)):
            if getattr(self, name).shape != (n, width):
                raise ValueError(f"{name} must have shape ({n}, {width})")

    def __len__(self) -> int:
        return len(self.tokens)


@dataclass(frozen=True, slots=True)
class LogReadResult:
    frames: LogFrames | None  # None when the file itself is unusable
    quarantine: list[QuarantineEntry] = field(default_factory=list)
    n_raw_frames: int = 0


class SensorIndex:
    """Existence checks for camera files by one directory listing per folder."""

    def __init__(self, sensor_root: Path) -> None:
        self.sensor_root = sensor_root
        self._folders: set[str] = set()
        self._files: set[str] = set()  # data paths, relative to sensor_root

    def exists(self, data_path: str) -> bool:
        if data_path in self._files:
            return True
        folder = data_path.rpartition("/")[0]
        if folder in self._folders:
            return False
        self._folders.add(folder)
        try:
            with os.scandir(self.sensor_root / folder) as entries:
                self._files.update(f"{folder}/{e.name}" for e in entries if e.is_file())
        except (FileNotFoundError, NotADirectoryError):
            pass
        return data_path in self._files


def load_log_pickle(path: Path, *, trusted: bool = False) -> Any:
    """Unpickle a log file; ``InputFormatError`` names the file and the cause."""
    data = path.read_bytes()  # OSError propagates: the caller retries I/O, not bad bytes
    try:
        if trusted:
            return pickle.loads(data)
        return _NumpyOnlyUnpickler(io.BytesIO(data), len(data)).load()
    except Exception as exc:  # corrupt or truncated files raise many types (MemoryError for a huge length field)
        raise InputFormatError(
            f"cannot unpickle ({_clip(f'{type(exc).__name__}: {exc}', 300)}); expected a NAVSIM log pickle "
            "(list of frame dicts)"
        ) from None


def _as_frame_list(raw: Any) -> tuple[list[Any], str]:
    if isinstance(raw, list):
        return raw, "v1.1"
    if isinstance(raw, dict) and raw and all(isinstance(v, list) for v in raw.values()):
        # OpenScene v1.0: scene_token -> frames. Flatten to one time-ordered log;
        # frames shared by two scenes appear once.
        frames, seen = [], set()
        for scene in raw.values():
            for frame in scene:
                token = frame.get("token") if isinstance(frame, dict) else None
                if isinstance(token, str):
                    if token in seen:
                        continue
                    seen.add(token)
                frames.append(frame)  # frames without a usable token go on, to be quarantined
        frames.sort(key=_time_key)  # stable: frames without an integer timestamp keep their place at the end
        return frames, "v1.0"
    raise InputFormatError(
        f"top level is a {type(raw).__name__}; expected a list of frame dicts (NAVSIM v1.1) "
        "or a dict of scene_token -> list of frames (OpenScene v1.0)"
    )


def read_log(path: Path, navsim_root: Path, split: str, *, trusted_pickle: bool = False) -> LogReadResult:
    """Parse and validate one log pickle; never raises for bad content, only for I/O errors."""
    with gc_paused():
        return _read_log(path, navsim_root, split, trusted_pickle)


def _read_log(path: Path, navsim_root: Path, split: str, trusted_pickle: bool) -> LogReadResult:
    source = _relative(path, navsim_root)
    log_name = path.stem
    try:
        raw, version = _as_frame_list(load_log_pickle(path, trusted=trusted_pickle))
    except InputFormatError as exc:
        return LogReadResult(None, [QuarantineEntry(source, "dropped_file", f"{source}: {exc}", log_name)])

    quarantine: list[QuarantineEntry] = []

    def reject(i: int, frame: Any, problem: str, action: str = "dropped_frame") -> None:
        token = frame.get("token") if isinstance(frame, dict) else None
        token = token if _usable_token(token) else None
        where = f"{source} frame {i}" + (f" (token {token})" if token else "")
        quarantine.append(QuarantineEntry(source, action, f"{where}: {problem}", log_name, i, token))

    # 1. structure, per frame
    candidates: list[tuple[int, dict]] = []
    for i, frame in enumerate(raw):
        problem = _structure_problem(frame, split)
        if problem:
            reject(i, frame, problem)
        else:
            candidates.append((i, frame))

    # 2. numbers, vectorised over the structurally sound frames
    if candidates:
        trans = np.array([f["ego2global_translation"] for _, f in candidates], dtype=np.float64).reshape(-1, 3)
        rot = np.array([f["ego2global_rotation"] for _, f in candidates], dtype=np.float64).reshape(-1, 4)
        dyn = np.array([f["ego_dynamic_state"] for _, f in candidates], dtype=np.float64).reshape(-1, 4)
        cmd = np.array([f["driving_command"] for _, f in candidates], dtype=np.float64).reshape(-1, 4)
        with np.errstate(over="ignore", invalid="ignore"):  # huge values are refused below, not warned about
            bad_pose = ~np.isfinite(trans).all(1) | ~np.isfinite(rot).all(1)
            far = (np.abs(trans) > MAX_COORDINATE_M).any(1)
            norm = np.linalg.norm(np.where(np.isfinite(rot), rot, 1.0), axis=1)
            bad_rot = ~((norm >= QUATERNION_NORM[0]) & (norm <= QUATERNION_NORM[1]))
            bad_dyn = ~np.isfinite(dyn).all(1)
            huge_dyn = (np.abs(dyn) > MAX_DYNAMIC).any(1)
            one_hot = np.isin(cmd, (0.0, 1.0)).all(1) & ((cmd == 1.0).sum(1) == 1)
        keep = np.ones(len(candidates), dtype=bool)
        for k, (i, frame) in enumerate(candidates):
            if bad_pose[k]:
                reject(i, frame, f"pose is not finite (translation {trans[k].tolist()}, rotation {rot[k].tolist()}); expected finite numbers")
            elif far[k]:
                reject(i, frame, f"ego2global_translation {trans[k].tolist()} lies beyond {MAX_COORDINATE_M:g} m of the map's origin; expected map coordinates in metres")
            elif bad_rot[k]:
                what = "zero norm" if norm[k] < QUATERNION_NORM[0] else f"norm {norm[k]:.3g}"
                reject(i, frame, f"ego2global_rotation {rot[k].tolist()} has {what}; expected a unit (w, x, y, z) quaternion")
            elif bad_dyn[k]:
                reject(i, frame, f"ego_dynamic_state {dyn[k].tolist()} is not finite; expected [vx, vy, ax, ay]")
            elif huge_dyn[k]:
                reject(i, frame, f"ego_dynamic_state {dyn[k].tolist()} exceeds {MAX_DYNAMIC:g} in magnitude; expected [vx, vy, ax, ay] in m/s and m/s^2")
            elif not one_hot[k]:
                reject(i, frame, f"driving_command {cmd[k].tolist()} is not one-hot; expected (left, straight, right, unknown)")
            else:
                continue
            keep[k] = False
    else:
        trans, rot, dyn, cmd, keep = (np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 4)), np.zeros((0, 4)), np.zeros(0, bool))

    # 3. order and uniqueness, in file order
    order_keep = np.zeros(len(candidates), dtype=bool)
    seen_tokens: dict[str, int] = {}
    last_ts, last_i = None, None
    for k, (i, frame) in enumerate(candidates):
        if not keep[k]:
            continue
        token, ts = frame["token"], int(frame["timestamp"])
        if token in seen_tokens:
            reject(i, frame, f"duplicate token, first seen at frame {seen_tokens[token]}; expected unique frame tokens")
            continue
        if last_ts is not None and ts <= last_ts:
            kind = "duplicates" if ts == last_ts else "is before"
            reject(i, frame, f"timestamp {ts} {kind} the previous frame's {last_ts} (frame {last_i}); expected strictly increasing timestamps")
            continue
        seen_tokens[token] = i
        last_ts, last_i = ts, i
        order_keep[k] = True

    kept = [candidates[k] for k in np.flatnonzero(order_keep)]
    # 4. camera files: missing images keep the pose (neighbours need it) but the frame is no sample
    sensors = SensorIndex(navsim_root / "sensor_blobs" / split)
    cam_paths: dict[str, list[str]] = {cam: [] for cam in CAMERAS}
    missing_cameras: list[list[str]] = []
    for i, frame in kept:
        cams = frame["cams"]
        missing = []
        for cam in CAMERAS:
            data_path = cams[cam]["data_path"]
            cam_paths[cam].append(data_path)
            if not sensors.exists(data_path):
                missing.append(cam)
        missing_cameras.append(missing)
        if missing:
            files = ", ".join(f"sensor_blobs/{split}/{_clip(cams[c]['data_path'], 200)}" for c in missing)
            reject(i, frame, f"missing image file(s) {files}; expected every camera file to exist (incomplete download?); kept for its pose only", "kept_pose_only")
    # 5. the annotated boxes: a bad box is dropped, the frame keeps the rest (clap.navsim.annotations)
    scenes: list[FrameScene | None] = []
    for i, frame in kept:
        scene, box_problems, unusable = read_scene(frame.get("anns"), _usable_token, _show)
        if unusable:
            reject(i, frame, f"{unusable}; the frame is kept without its boxes", "dropped_annotations")
        for problem in box_problems:
            reject(i, frame, f"{problem}; the box is dropped, the frame kept", "dropped_box")
        scenes.append(scene)

    sel = np.flatnonzero(order_keep)
    frames = LogFrames(
        source=source,
        log_name=log_name,
        split=split,
        format_version=version,
        frame_index=np.array([i for i, _ in kept], dtype=np.int64),
        tokens=[f["token"] for _, f in kept],
        scene_tokens=[f["scene_token"] for _, f in kept],
        frame_idx=np.array([int(f["frame_idx"]) for _, f in kept], dtype=np.int64),
        timestamp_us=np.array([int(f["timestamp"]) for _, f in kept], dtype=np.int64),
        map_location=[f["map_location"] for _, f in kept],
        roadblock_ids=[[str(r) for r in f["roadblock_ids"]] for _, f in kept],
        translation=trans[sel],
        rotation=rot[sel],
        dynamic=dyn[sel],
        command=np.argmax(cmd[sel], axis=1).astype(np.int32) if len(sel) else np.zeros(0, np.int32),
        cam_paths=cam_paths,
        lidar_paths=[f.get("lidar_path") for _, f in kept],
        missing_cameras=missing_cameras,
        scenes=scenes,
    )
    quarantine.sort(key=lambda q: (q.frame_index if q.frame_index is not None else -1))
    return LogReadResult(frames, quarantine, n_raw_frames=len(raw))


_SHAPES = (("ego2global_translation", (3,)), ("ego2global_rotation", (4,)),
           ("ego_dynamic_state", (4,)), ("driving_command", (4,)))


def _time_key(frame: Any) -> tuple[int, int]:
    ts = frame.get("timestamp") if isinstance(frame, dict) else None
    if isinstance(ts, (int, np.integer)) and not isinstance(ts, bool):
        return (0, int(ts))
    return (1, 0)


def _usable_token(token: Any) -> bool:
    return isinstance(token, str) and 0 < len(token) <= MAX_TOKEN and _storable(token)


def _integer(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _string_problem(key: str, value: Any) -> str | None:
    if not isinstance(value, str):
        return f"{key} {_show(value)} is not a string"
    if not _storable(value):
        return f"{key} {_show(value)} holds a character UTF-8 cannot encode (a lone surrogate); expected text"
    return None


def _structure_problem(frame: Any, split: str) -> str | None:
    """Why a frame's structure is unusable, or None."""
    if not isinstance(frame, dict):
        return f"frame is a {type(frame).__name__}; expected a dict"
    missing = REQUIRED_KEYS - frame.keys()
    if missing:
        return f"missing keys {sorted(missing)}; expected every key of a NAVSIM v1.1 frame"
    if not _usable_token(frame["token"]):
        return (f"token {_show(frame['token'])} is not a non-empty string of at most {MAX_TOKEN} characters "
                "that UTF-8 can encode")
    timestamp = frame["timestamp"]
    if not _integer(timestamp):
        return f"timestamp {_show(timestamp)} is not an integer; expected Unix time in microseconds"
    if not 0 <= int(timestamp) < MAX_TIMESTAMP_US:
        return f"timestamp {_show(timestamp)} lies outside 0..2^62; expected Unix time in microseconds"
    frame_idx = frame["frame_idx"]
    if not _integer(frame_idx):
        return f"frame_idx {_show(frame_idx)} is not an integer; expected the index within the scene"
    if not 0 <= int(frame_idx) < 2**63:
        return f"frame_idx {_show(frame_idx)} is negative or past int64; expected the index within the scene"
    for key in ("scene_token", "map_location"):
        problem = _string_problem(key, frame[key])
        if problem:
            return problem
    for key, shape in _SHAPES:
        value = frame[key]
        try:
            if type(value) is np.ndarray:  # the common case, without np.shape's overhead
                got, kind = value.shape, value.dtype.kind
            else:
                got = np.shape(value)
                kind = np.asarray(value).dtype.kind if got == shape else ""
        except Exception:  # ragged lists, integers past int64, ...
            got, kind = None, ""
        if got != shape:
            return f"{key} has shape {_show(got)}; expected {shape}"
        if kind not in "biuf":
            return f"{key} holds non-numeric values {_show(value)}; expected numbers"
    roadblocks = frame["roadblock_ids"]
    if not isinstance(roadblocks, (list, tuple)):
        return f"roadblock_ids is a {type(roadblocks).__name__}; expected a list of strings"
    for k, rb in enumerate(roadblocks):
        if not (isinstance(rb, str) and _storable(rb)) and not (_integer(rb) and -(2**63) <= int(rb) < 2**63):
            return f"roadblock_ids[{k}] is {_show(rb)}; expected a string (or an integer id within int64)"
    cams = frame["cams"]
    if not isinstance(cams, dict):
        return f"cams is a {type(cams).__name__}; expected a dict of the 8 cameras"
    if cams.keys() != CAMERA_SET:
        # keys of any type, sorted by how they read: mixed str and int keys do not compare
        unknown = sorted((_show(k) for k in cams if k not in CAMERA_SET))
        absent = sorted(CAMERA_SET - set(cams))
        parts = []
        if unknown:
            parts.append(f"unknown camera key(s) [{', '.join(unknown[:8])}{', ...' if len(unknown) > 8 else ''}]")
        if absent:
            parts.append(f"missing camera key(s) {absent}")
        return f"{' and '.join(parts)}; expected exactly {list(CAMERAS)}"
    for cam in CAMERAS:
        entry = cams[cam]
        if not isinstance(entry, dict) or not isinstance(entry.get("data_path"), str):
            return f"cams[{cam!r}] has no data_path string; expected a dict with data_path"
        problem = _path_problem(entry["data_path"])
        if problem:
            return (f"cams[{cam!r}].data_path {problem}; expected a path relative to sensor_blobs/{split} such as "
                    f"<log>/{cam}/<token>.jpg")
    lidar = frame.get("lidar_path")
    if lidar is not None:  # optional: a log without lidar is still a log
        problem = _path_problem(lidar)
        if problem:
            return (f"lidar_path {problem}; expected a path relative to sensor_blobs/{split} such as "
                    "<log>/MergedPointCloud/<token>.pcd")
    return None


def _relative(path: Path, root: Path) -> str:
    try:
        return path.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return path.as_posix()
