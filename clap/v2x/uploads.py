"""A vehicle's uploaded trace: one NAVSIM log in one tar archive, checked by ingestion's own reader before it is
accepted into the inbox, a NAVSIM folder the next refresh ingests (``sources.inbox``).

The archive holds ``<log>.pkl`` and the files its frames name, at the paths the pickle gives them relative to
``sensor_blobs/<split>/`` (``<log>/CAM_F0/<token>.jpg``, ``<log>/MergedPointCloud/<token>.pcd``). Everything in it
is hostile until checked: members must be regular files under those names (no links, no absolute or ``..``
paths, no devices), there is a cap on members and on unpacked bytes (a small archive can unpack to gigabytes),
the pickle goes through the restricted unpickler, and every frame must pass the reader's checks: a frame the
reader would drop refuses the whole upload, with the reader's reason, so the vehicle can mend and resend it.

An accepted log lands in the inbox by renames on one file system: its sensor folder first, the pickle last, so a
refresh that lists the inbox sees a log whole or not at all. A log name is uploaded once. A write that fails (a full
disk) keeps nothing and answers 507 (503 for another failure); a process killed mid-upload leaves only its folder
under ``.staging``, which no reader of the inbox lists and ``sweep_staging`` removes once its process is gone.
"""

from __future__ import annotations

import errno
import io
import os
import re
import shutil
import socket
import tarfile
import uuid
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from clap.errors import ClapError
from clap.file_lock import exclusive
from clap.lease import process_gone
from clap.navsim import CAMERAS
from clap.navsim.reader import read_log

_LOG_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
_SENSOR_DIRS = set(CAMERAS) | {"MergedPointCloud"}
_SENSOR_SUFFIXES = {".jpg", ".jpeg", ".png", ".pcd"}
REFUSING_ACTIONS = ("dropped_file", "dropped_frame")  # what the reader does to input it will not ingest
# a staging folder names its host and process: several services may share an inbox, and only the host that
# made a folder can tell whether its process is still alive
_HOST = re.sub(r"[^A-Za-z0-9.]", "_", socket.gethostname())[:64] or "host"


@dataclass(frozen=True, slots=True)
class UploadSettings:
    split: str = "trainval"  # the inbox's split: an uploaded trace is training data
    max_members: int = 20_000
    max_unpacked_bytes: int = 1 << 30


class UploadRefused(ClapError):
    """An upload the inbox will not take: ``status`` is the HTTP status the service answers with."""

    def __init__(self, status: int, reason: str) -> None:
        super().__init__(reason)
        self.status = status
        self.reason = reason

    def __reduce__(self):  # back from an upload-checking process whole, status and all
        return type(self), (self.status, self.reason)


@dataclass(frozen=True, slots=True)
class AcceptedUpload:
    log_name: str
    n_frames: int
    n_files: int
    notes: tuple[str, ...]  # the reader's non-refusing findings (a box it dropped, a frame kept pose-only)


def _members(archive: tarfile.TarFile, settings: UploadSettings) -> tuple[tarfile.TarInfo, list[tarfile.TarInfo]]:
    """The pickle's member and the sensor files', checked by name and kind before anything is written."""
    pickles, sensors, total = [], [], 0
    for k, member in enumerate(archive):
        if k >= settings.max_members:
            raise UploadRefused(413, f"the archive has more than {settings.max_members} members")
        name = member.name
        parts = PurePosixPath(name).parts
        if name.startswith("/") or ".." in parts or "\\" in name or "\x00" in name or not parts:
            raise UploadRefused(400, f"archive member {name!r}: expected a relative path without '..'")
        if member.isdir():
            continue
        if not member.isfile():
            raise UploadRefused(400, f"archive member {name!r} is not a regular file (links and devices are refused)")
        total += member.size
        if total > settings.max_unpacked_bytes:
            raise UploadRefused(413, f"the archive unpacks to more than {settings.max_unpacked_bytes:,} bytes")
        if len(parts) == 1 and name.endswith(".pkl"):
            pickles.append(member)
        else:
            sensors.append(member)
    if len(pickles) != 1:
        raise UploadRefused(400, f"the archive must hold exactly one <log>.pkl at its top, found {len(pickles)}")
    log_name = pickles[0].name[:-len(".pkl")]
    if not _LOG_NAME.match(log_name):
        raise UploadRefused(400, f"log name {log_name!r}: use letters, digits and . _ - (at most 128)")
    for member in sensors:
        parts = PurePosixPath(member.name).parts
        if (len(parts) != 3 or parts[0] != log_name or parts[1] not in _SENSOR_DIRS
                or PurePosixPath(parts[2]).suffix.lower() not in _SENSOR_SUFFIXES):
            raise UploadRefused(400, f"archive member {member.name!r}: expected {log_name}/<CAMERA or "
                                     "MergedPointCloud>/<file>.jpg|.png|.pcd")
    return pickles[0], sensors


def _unstorable(exc: OSError) -> UploadRefused:
    """A write into the inbox that failed: 507 when its disk is full, else 503; the vehicle may send it again."""
    full = exc.errno in (errno.ENOSPC, errno.EDQUOT)
    return UploadRefused(507 if full else 503, f"the inbox could not store the upload ({exc.strerror or exc}); "
                                               "nothing was kept, send it again later")


def sweep_staging(inbox: str | os.PathLike) -> int:
    """Remove the staging folders this host's dead processes left in ``inbox`` (a check killed mid-upload never
    cleans up after itself); the number removed."""
    removed = 0
    try:
        folders = list((Path(inbox) / ".staging").iterdir())
    except FileNotFoundError:
        return 0
    for folder in folders:
        host, pid = _staging_owner(folder.name)
        if host != _HOST or pid is None or not process_gone(pid):
            continue
        shutil.rmtree(folder, ignore_errors=True)
        removed += 1
    return removed


def _staging_owner(name: str) -> tuple[str, int | None]:
    parts = name.rsplit("-", 2)
    if len(parts) != 3 or not parts[1].isdigit():
        return "", None
    return parts[0], int(parts[1])


def accept_upload(data: bytes, inbox: str | os.PathLike, settings: UploadSettings = UploadSettings()) -> AcceptedUpload:
    """Check one uploaded archive and move it into ``inbox``; raises UploadRefused (nothing written) otherwise."""
    inbox = Path(inbox)
    try:
        archive = tarfile.open(fileobj=io.BytesIO(data), mode="r:*")
    except (tarfile.TarError, EOFError, OSError) as exc:
        raise UploadRefused(400, f"not a tar archive ({exc})") from None
    split = settings.split
    staging = inbox / ".staging" / f"{_HOST}-{os.getpid()}-{uuid.uuid4().hex}"
    try:
        with archive:
            try:
                pickle_member, sensors = _members(archive, settings)
            except tarfile.TarError as exc:
                raise UploadRefused(400, f"the archive is damaged ({exc})") from None
            log_name = pickle_member.name[:-len(".pkl")]
            target_pickle = inbox / "navsim_logs" / split / f"{log_name}.pkl"
            if target_pickle.exists():
                raise UploadRefused(409, f"log {log_name} was uploaded before; a log name is uploaded once")
            staged_pickle = staging / "navsim_logs" / split / f"{log_name}.pkl"
            staged_pickle.parent.mkdir(parents=True)
            try:
                for member, out in [(pickle_member, staged_pickle)] + [
                        (m, staging / "sensor_blobs" / split / m.name) for m in sensors]:
                    out.parent.mkdir(parents=True, exist_ok=True)
                    source = archive.extractfile(member)
                    with open(out, "wb") as f:
                        shutil.copyfileobj(source, f)
            except OSError as exc:
                raise _unstorable(exc) from None
        result = read_log(staged_pickle, staging, split)
        refusals = [q.reason for q in result.quarantine if q.action in REFUSING_ACTIONS]
        if result.frames is None or not len(result.frames) or refusals:
            reasons = refusals or [q.reason for q in result.quarantine] or ["the log holds no frame"]
            more = f" (and {len(reasons) - 3} more)" if len(reasons) > 3 else ""
            raise UploadRefused(422, "; ".join(reasons[:3]) + more)
        # an upload carries its own files: a path into another log's folder would, once in the inbox, read that
        # log's images (another vehicle's) as this log's, and outside this log's fingerprint
        own = f"{log_name}/"
        foreign = [p for paths in result.frames.cam_paths.values() for p in paths if not p.startswith(own)]
        foreign += [p for p in result.frames.lidar_paths if p is not None and not p.startswith(own)]
        if foreign:
            raise UploadRefused(422, f"{log_name}.pkl names {len(foreign)} sensor file(s) outside its own folder "
                                     f"{own} (the first: {foreign[0][:200]!r}); expected paths {own}<CAMERA>/<file>")
        notes = tuple(q.reason for q in result.quarantine)
        with exclusive(inbox / ".uploads.lock"):
            if target_pickle.exists():
                raise UploadRefused(409, f"log {log_name} was uploaded before; a log name is uploaded once")
            sensor_dir = staging / "sensor_blobs" / split / log_name
            target_sensors = inbox / "sensor_blobs" / split / log_name
            moved = False
            try:
                if sensor_dir.exists():
                    if target_sensors.exists():
                        # under the lock and without its pickle, this folder is what an upload killed between its
                        # two renames left (a failed rename moves it back): this upload's files replace it
                        shutil.rmtree(target_sensors)
                    target_sensors.parent.mkdir(parents=True, exist_ok=True)
                    os.rename(sensor_dir, target_sensors)
                    moved = True
                target_pickle.parent.mkdir(parents=True, exist_ok=True)
                os.rename(staged_pickle, target_pickle)
            except OSError as exc:
                if moved:  # a sensor folder without its pickle would refuse the log's next upload as a duplicate
                    os.rename(target_sensors, sensor_dir)
                raise _unstorable(exc) from None
        return AcceptedUpload(log_name, len(result.frames), len(sensors) + 1, notes)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
