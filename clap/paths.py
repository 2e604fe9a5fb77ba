"""Paths built from data (a table row, a log pickle, a command's argument) stay under the folder they are meant for.

A NAVSIM camera ``data_path`` such as ``../../../../etc/hostname``, or an absolute one, joined to a root with ``/``
names a file anywhere on the machine: an older clap, a hand-edited table or a crafted log could then make
augmentation, export or weather rendering write over files outside their folder. Every such path goes through
``under_root`` where it is used, whatever checks the data passed when it was ingested.

The check is on the path's text: a relative path without ``..`` parts cannot leave its root by itself. Symbolic links
inside a root are the user's own layout (a data set's camera folders are often links to another disk) and are
followed as the file system follows them.
"""

from __future__ import annotations

import os
from pathlib import Path, PurePosixPath, PureWindowsPath

from clap.errors import ClapError


def under_root(root: str | os.PathLike, relative: str | os.PathLike, what: str) -> Path:
    """``root / relative``, refused unless ``relative`` is a non-empty relative path without ``..`` parts.

    ``what`` names where ``relative`` came from (the frame and camera, the row, the argument): the error repeats it
    with the path and the root, so the user can find what to mend.
    """
    text = os.fspath(relative) if isinstance(relative, (str, os.PathLike)) else None
    if not isinstance(text, str):
        raise ClapError(f"{what}: expected a relative path under {root}, got {relative!r} (nothing was written)")
    # both separators: a path written on Windows must not slip a '..\' past a POSIX reading of it
    parts = set(PurePosixPath(text).parts) | set(PureWindowsPath(text).parts)
    absolute = PurePosixPath(text).is_absolute() or PureWindowsPath(text).anchor != ""
    if not text.strip() or "\x00" in text or absolute or ".." in parts:
        raise ClapError(f"{what}: path {text!r} leaves {root}; expected a relative path under it, without '..' "
                        "parts (nothing was written)")
    return Path(root) / text
