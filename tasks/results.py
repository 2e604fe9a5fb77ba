"""Where cached tasks keep their results: beside the catalog they read and write, at ``<catalog root>/_results``.

Prefect's default store is a folder under the home of whichever process runs a task (``~/.prefect/storage``). On a
cluster each machine resolves that path on its own disk, so a result written by one worker is invisible to the
next one that gets the same task, and "nothing new recomputes nothing" would hold only on the worker that ran it
first. Every process of a refresh already reaches the catalog root, so the results live there, read and written
through the same pyarrow file system as the catalog's own files (a local folder, or ``s3://...``; Prefect's
``RemoteFileSystem`` would need ``s3fs``, which this project does not install). Each result file holds its cache
record too (Prefect writes the record's metadata with the result when no separate key storage is configured), and
no cache lock is taken, so nothing of a task's cache is left in any process's home.

The files are Prefect's result records: pickles, read back only by cached tasks. Whoever can write the catalog
can write them, as anyone who could write a Prefect home could write the ones there.
"""

from __future__ import annotations

import asyncio
import functools
import re
import uuid

import pyarrow.fs as pafs
from prefect.filesystems import WritableFileSystem
from pydantic import Field

from clap.catalog import Catalog
from clap.faults import commit_point

RESULTS_DIR = "_results"
_KEY = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
_TASK_KEY = re.compile(r"([a-z][a-z-]*)-[0-9a-f]{32}")  # "ingest-log-" + a 32-digit stable_hash


def _filesystem(basepath: str) -> tuple[pafs.FileSystem, str]:
    # made for each read and write, as the catalog makes its own: it reads the endpoint and credentials from the
    # environment of the moment (a handful of calls per task, next to the catalog's own)
    return pafs.FileSystem.from_uri(basepath)


class CatalogResults(WritableFileSystem):
    """Prefect result storage over pyarrow's file system: ``basepath`` is a folder or an object-store URI."""

    _block_type_name = "CLAP catalog results"

    basepath: str = Field(description="<catalog root>/_results: an absolute folder or an object-store URI")

    def _resolve_path(self, path: str) -> str:
        """``path`` (a cache key, or a key already joined to ``basepath``) as a full path under ``basepath``;
        anything else is refused, so a key never reaches outside the results folder."""
        base = self.basepath.rstrip("/")
        if path in ("", None):
            return base
        key = path[len(base) + 1:] if path.startswith(base + "/") else path
        if not _KEY.fullmatch(key):
            raise ValueError(f"result key {path!r} is not a plain file name under {base}")
        return f"{base}/{key}"

    def _open(self, path: str) -> tuple[pafs.FileSystem, str, str]:
        """The file system, the results folder in its terms, and the record's file there."""
        fs, root = _filesystem(self.basepath.rstrip("/"))
        return fs, root, f"{root}/{self._resolve_path(path).rsplit('/', 1)[1]}"

    def read_path(self, path: str, _sync: bool | None = None) -> bytes:
        fs, _, file = self._open(path)
        with fs.open_input_stream(file) as stream:
            return stream.read()

    def write_path(self, path: str, content: bytes, _sync: bool | None = None) -> str:
        """Write under a temporary name, then move it to the key: a reader sees a whole record or none (a killed
        writer leaves a stray temporary file, never a truncated record)."""
        fs, root, final = self._open(path)
        name = final.rsplit("/", 1)[1]
        # a cache key's prefix names the task (results:ingest-log:written); a failure's record has a random name
        task = _TASK_KEY.fullmatch(name)
        point = f"results:{task.group(1) if task else 'failure'}"
        fs.create_dir(root, recursive=True)
        tmp = f"{root}/.{name}.{uuid.uuid4().hex}.tmp"
        with fs.open_output_stream(tmp) as stream:
            stream.write(content)
        commit_point(f"{point}:written")
        fs.move(tmp, final)
        commit_point(f"{point}:renamed")
        return self._resolve_path(path)

    # Prefect calls the a-prefixed methods from its async engine
    async def aread_path(self, path: str) -> bytes:
        return await asyncio.to_thread(self.read_path, path)

    async def awrite_path(self, path: str, content: bytes) -> str:
        return await asyncio.to_thread(self.write_path, path, content)


@functools.lru_cache(maxsize=64)
def catalog_results(catalog_root: str) -> CatalogResults:
    """The result storage of the catalog at ``catalog_root`` (kept per root: a Catalog reads its spec when made,
    and every cached task run asks once)."""
    return CatalogResults(basepath=f"{Catalog(catalog_root).root}/{RESULTS_DIR}")
