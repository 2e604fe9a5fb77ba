"""A NAVSIM-format folder that shows some logs of another, by symbolic links: a staging source for a refresh (the
logs delivered so far), made without copying a byte of sensor data."""

from __future__ import annotations

import os
from pathlib import Path

from clap.errors import ClapError
from clap.navsim.discover import log_paths


def link_logs(source: str | Path, out: str | Path, splits: tuple[str, ...], exclude: tuple[str, ...] = ()) -> Path:
    """Link ``source``'s logs of ``splits`` (pickles and sensor folders) under ``out``, all but ``exclude`` (log
    names); linking a log that is already there is a no-op, so a later call with a shorter ``exclude`` delivers
    the logs it held back."""
    source, out = Path(source).resolve(), Path(out)
    for split in splits:
        (out / "navsim_logs" / split).mkdir(parents=True, exist_ok=True)
        (out / "sensor_blobs" / split).mkdir(parents=True, exist_ok=True)
        for pkl in log_paths(source, split):
            if pkl.stem in exclude:
                continue
            targets = [(pkl, out / "navsim_logs" / split / pkl.name)]
            blobs = source / "sensor_blobs" / split / pkl.stem
            if blobs.is_dir():
                targets.append((blobs, out / "sensor_blobs" / split / pkl.stem))
            for target, link in reversed(targets):  # the sensor folder first: a log is never seen without its images
                if link.is_symlink() or link.exists():
                    if link.resolve() != target:
                        raise ClapError(f"{link} exists and is not a link to {target}")
                    continue
                os.symlink(target, link)
    return out
