"""The vehicle's side of an upload: one NAVSIM log and the sensor files its frames name, packed as the archive the
service's inbox takes (clap.v2x.uploads)."""

from __future__ import annotations

import io
import tarfile
from pathlib import Path

from clap.errors import ClapError
from clap.paths import under_root


def pack_log(navsim_root: str | Path, split: str, log_name: str) -> bytes:
    """A gzip'd tar of ``navsim_logs/<split>/<log>.pkl`` (as ``<log>.pkl``) and ``sensor_blobs/<split>/<log>/``'s
    camera and lidar files (at ``<log>/<sensor>/<file>``)."""
    root = Path(navsim_root)
    pickle_path = under_root(root / "navsim_logs" / split, f"{log_name}.pkl", f"log {log_name!r}")
    if not pickle_path.is_file():
        raise ClapError(f"{pickle_path} does not exist: no log {log_name!r} in split {split!r} of {root}")
    sensors = under_root(root / "sensor_blobs" / split, log_name, f"log {log_name!r}")
    buffer = io.BytesIO()
    # dereference: a data set's camera folders are often links to another disk; the archive carries the files
    with tarfile.open(fileobj=buffer, mode="w:gz", compresslevel=1, dereference=True) as archive:
        archive.add(pickle_path, arcname=f"{log_name}.pkl", recursive=False)
        if sensors.is_dir():
            for sensor in sorted(p for p in sensors.iterdir() if p.is_dir()):
                for file in sorted(p for p in sensor.iterdir() if p.is_file()):
                    archive.add(file, arcname=f"{log_name}/{sensor.name}/{file.name}", recursive=False)
    return buffer.getvalue()
