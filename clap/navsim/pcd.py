"""The merged lidar sweep of a NAVSIM frame: the binary ``.pcd`` layout the devkits read, and a reader for it.

NAVSIM's ``Lidar.from_paths`` hands the file to nuplan-devkit's ``LidarPointCloud.from_buffer(..., "pcd")``, which
parses the header line by line (``#`` lines skipped, keys lower-cased; exactly VERSION FIELDS SIZE TYPE COUNT WIDTH
HEIGHT VIEWPOINT POINTS DATA, no blank line), accepts only ``DATA binary`` and COUNT 1, reads POINTS packed records
of the header's types (I/U/F with SIZE bytes, little-endian here) and returns the fields x y z intensity ring
lidar_info as a (6, N) float32 array. Neither devkit's code says which SIZE/TYPE the real logs give each field,
and the parser casts every field to float32 whatever it is; this project writes x y z as 4-byte floats and
intensity (0-255), ring and lidar_info as unsigned bytes: 15 bytes a point.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clap.errors import InputFormatError

FIELDS = ("x", "y", "z", "intensity", "ring", "lidar_info")  # the order nuplan's to_pcd_bin2 returns
HEADER_KEYS = ("version", "fields", "size", "type", "count", "width", "height", "viewpoint", "points", "data")
# one packed record per point, 15 bytes, as the header written with it says (SIZE 4 4 4 1 1 1, TYPE F F F U U U)
POINT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "u1"), ("ring", "u1"),
                        ("lidar_info", "u1")])
_TYPE_CODES = {"F": "f", "I": "i", "U": "u"}


@dataclass(frozen=True, slots=True)
class PcdHeader:
    version: str
    fields: tuple[str, ...]
    size: tuple[int, ...]  # bytes per field
    type: tuple[str, ...]  # F float, I signed, U unsigned
    count: tuple[int, ...]
    width: int
    height: int
    viewpoint: tuple[float, ...]  # tx ty tz qw qx qy qz
    points: int
    data: str  # ascii / binary / binary_compressed


@dataclass(frozen=True, slots=True)
class LidarSweep:
    header: PcdHeader
    points: np.ndarray  # (6, N) float32: x, y, z (lidar frame, metres), intensity, ring, lidar_info


def _parse_header(data: bytes, source: str) -> tuple[PcdHeader, int]:
    """The header and the offset of the first point record."""
    values: dict[str, list[str]] = {}
    offset = 0
    while "data" not in values:
        end = data.find(b"\n", offset)
        if end < 0:
            raise InputFormatError(f"{source}: the .pcd header ends before its DATA line")
        line = data[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if line.startswith("#"):
            continue
        key, *rest = line.split()
        if not rest or key.lower() not in HEADER_KEYS:
            raise InputFormatError(f"{source}: unexpected .pcd header line {line!r}; expected one of "
                                   f"{', '.join(k.upper() for k in HEADER_KEYS)} with values")
        values[key.lower()] = rest
    missing = [k.upper() for k in HEADER_KEYS if k not in values]
    if missing:
        raise InputFormatError(f"{source}: the .pcd header lacks {', '.join(missing)}")
    try:
        header = PcdHeader(
            version=values["version"][0], fields=tuple(values["fields"]), size=tuple(map(int, values["size"])),
            type=tuple(values["type"]), count=tuple(map(int, values["count"])), width=int(values["width"][0]),
            height=int(values["height"][0]), viewpoint=tuple(map(float, values["viewpoint"])),
            points=int(values["points"][0]), data=values["data"][0])
    except ValueError as e:
        raise InputFormatError(f"{source}: a .pcd header number does not parse ({e})") from None
    if not len(header.fields) == len(header.size) == len(header.type) == len(header.count):
        raise InputFormatError(f"{source}: FIELDS, SIZE, TYPE and COUNT name different numbers of fields")
    if any(c != 1 for c in header.count) or any(t not in _TYPE_CODES for t in header.type):
        raise InputFormatError(f"{source}: expected COUNT 1 and TYPE F/I/U for every field, got "
                               f"COUNT {header.count} TYPE {header.type}")
    if header.data != "binary":
        raise InputFormatError(f"{source}: DATA {header.data}; the devkit reads only DATA binary")
    absent = [f for f in FIELDS if f not in header.fields]
    if absent:
        raise InputFormatError(f"{source}: the .pcd has no field {', '.join(absent)}; a NAVSIM merged sweep has "
                               f"{' '.join(FIELDS)}")
    return header, offset


def parse_pcd(data: bytes, source: str = "<bytes>") -> LidarSweep:
    """A binary .pcd's header and its points in the devkit's (6, N) float32 layout; ``source`` names it in errors."""
    header, offset = _parse_header(data, source)
    record = np.dtype([(f, f"<{_TYPE_CODES[t]}{s}") for f, t, s in zip(header.fields, header.type, header.size)])
    need = record.itemsize * header.points
    if len(data) - offset < need:
        raise InputFormatError(f"{source}: {header.points} points need {need} bytes after the header, "
                               f"the file holds {len(data) - offset}")
    rows = np.frombuffer(data, record, count=header.points, offset=offset)
    return LidarSweep(header, np.stack([rows[f].astype(np.float32) for f in FIELDS]) if header.points
                      else np.zeros((len(FIELDS), 0), np.float32))


def read_pcd(path: str | Path) -> LidarSweep:
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputFormatError(f"{path}: no such lidar file") from None
    return parse_pcd(data, str(path))
