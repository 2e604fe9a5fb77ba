"""A catalog's integrity, checked: what ``clap doctor`` reports and what ``--repair`` may remove.

Checked, for every declared table that exists:

- its schema (column names and types) against data_catalog/catalog.yaml;
- every data file its current version names exists with the size the Delta log recorded;
- every file a current row names (columns declared with ``file:``) exists, and its bytes match the digest the row
  (or, for content-addressed files, the file's own name) records;
- the prompt registry: every roadblock's current pair, replayed from its decisions, names a file that is there.

And found, but never touched unless ``repair`` is asked for:

- orphans: files that no commit references: Delta data files no log entry names (a writer died before its
  commit), staged shards and content-addressed files no row or commit lineage names (a run died before its
  commit), edited images no row of any version names, and temporary files of interrupted writes. Files of a
  dataset declared ``pending`` (journaled answers, paid for and not yet committed) are counted, never orphans.

Orphans are harmless to readers (nothing points at them), so they are reported apart from damage. ``repair``
removes orphans only: a committed row, and every file a committed row or lineage names, is never touched.
"""

from __future__ import annotations

import hashlib
import json
import posixpath
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Literal
from urllib.parse import unquote

import pyarrow as pa
import pyarrow.fs as pafs
import pyarrow.parquet as pq
from deltalake import DeltaTable

from clap.catalog import AUGMENTED_ROOT, Catalog
from clap.catalog_spec import DatasetSpec
from clap.promote.registry import read_rows, stacks

ProblemKind = Literal["schema", "missing", "corrupt", "registry", "undeclared", "orphan"]
_HASH_CHUNK = 1 << 20
RESULTS_DIR = "_results"  # <root>/_results: the cached tasks' results (tasks/results.py)
_LOG_TEMP = re.compile(r"\.tmp$|^_delta_log/_commit_")  # a log entry delta-rs was writing when its process died


@dataclass(frozen=True, slots=True)
class Problem:
    kind: ProblemKind
    path: str  # relative to the catalog root
    reason: str  # one line

    def line(self) -> str:
        return f"{self.kind}: {self.path}: {self.reason}"


@dataclass(frozen=True, slots=True)
class Report:
    root: str
    problems: tuple[Problem, ...]
    tables: int = 0  # tables checked
    files_hashed: int = 0  # referenced files whose bytes were checked
    data_files: int = 0  # Delta data files of current versions checked
    pending: int = 0  # files of pending datasets (journaled answers a later run commits): kept, never orphans

    @property
    def damage(self) -> tuple[Problem, ...]:
        return tuple(p for p in self.problems if p.kind != "orphan")

    @property
    def orphans(self) -> tuple[Problem, ...]:
        return tuple(p for p in self.problems if p.kind == "orphan")


@dataclass(slots=True)
class _Scan:
    """What the walk over the tables learnt (internal, mutable)."""

    problems: list[Problem] = field(default_factory=list)
    referenced: set[str] = field(default_factory=set)  # catalog-relative paths some row or lineage names
    # a data file that names files could not be read: what it names is unknown, so no file may be called an orphan
    references_unknown: bool = False
    tables: int = 0
    hashed: int = 0
    data_files: int = 0
    pending: int = 0


def check(catalog: Catalog) -> Report:
    """Every problem of ``catalog``, damage first, each with a one-line reason."""
    fs, root = catalog._fs, catalog._fs_root
    scan = _Scan()
    registry_paths = _check_registry(catalog, scan)
    for name, spec in sorted(catalog.spec.datasets.items()):
        if spec.kind == "table":
            _check_table(catalog, spec, scan, registry_paths)
    present = set(_files_under(fs, root, "tables"))
    declared = {f"tables/{n}" for n, s in catalog.spec.datasets.items() if s.kind == "table"}
    for table_dir in sorted({"/".join(p.split("/")[:2]) for p in present} - declared):
        scan.problems.append(Problem("undeclared", table_dir, "a table folder data_catalog/catalog.yaml does not "
                                                              "declare (written by another version of clap?)"))
    # with an unreadable row, what it names is unknown: repair would remove it, so nothing is called an orphan
    if not scan.references_unknown:
        _find_file_orphans(fs, root, scan, {n for n, d in catalog.spec.datasets.items() if d.pending})
    order = {"schema": 0, "missing": 1, "corrupt": 2, "registry": 3, "undeclared": 4, "orphan": 5}
    problems = sorted(scan.problems, key=lambda p: (order[p.kind], p.path))
    return Report(catalog.root, tuple(problems), scan.tables, scan.hashed, scan.data_files, scan.pending)


def _find_file_orphans(fs: pafs.FileSystem, root: str, scan: _Scan, pending: set[str]) -> None:
    for rel in _files_under(fs, root, "files"):
        if rel.split("/")[1] in pending:
            scan.pending += 1  # answers a later run commits
        elif rel not in scan.referenced:
            scan.problems.append(Problem("orphan", rel, _orphan_reason(rel, "no row or commit names it")))
    for rel in _files_under(fs, root, AUGMENTED_ROOT):
        if rel not in scan.referenced:
            scan.problems.append(Problem("orphan", rel, _orphan_reason(rel, "no row of any augmented_frames "
                                                                            "version names it")))
    # the task results' folder is a cache no commit names; only a result a killed writer never moved is garbage
    for rel in _files_under(fs, root, RESULTS_DIR):
        if rel.endswith(".tmp"):
            scan.problems.append(Problem("orphan", rel, _orphan_reason(rel, "")))


def repair(catalog: Catalog, report: Report) -> list[str]:
    """Remove the orphans of ``report`` (and nothing else); return their paths. A path a row or lineage names is
    never in ``report.orphans``, so no committed row loses a file."""
    removed = []
    for problem in report.orphans:
        target = f"{catalog._fs_root}/{problem.path}"
        if catalog._fs.get_file_info(target).type == pafs.FileType.File:
            catalog._fs.delete_file(target)
            removed.append(problem.path)
    return removed


# ---------------------------------------------------------------------------------------------------- tables
def _check_table(catalog: Catalog, spec: DatasetSpec, scan: _Scan, registry_paths: set[str]) -> None:
    fs, root = catalog._fs, catalog._fs_root
    rel_dir = f"tables/{spec.name}"
    uri = catalog.table_uri(spec.name)
    if not DeltaTable.is_deltatable(uri, storage_options=catalog.storage_options or None):
        for rel in _files_under(fs, root, rel_dir):  # a first commit that never landed
            scan.problems.append(Problem("orphan", rel, _orphan_reason(rel, "the table has no committed version")))
        return
    scan.tables += 1
    table = DeltaTable(uri, storage_options=catalog.storage_options or None)
    stored = pa.schema(table.schema().to_arrow())
    schema_ok = _check_schema(spec, stored, rel_dir, scan)
    ever = _data_files_ever(fs, f"{root}/{rel_dir}")
    for lineage in _lineages(table):
        scan.referenced.update(lineage.get("staged") or ())
    current = pa.table(table.get_add_actions(flatten=True))  # delta-rs answers in arro3; pyarrow reads it as is
    sizes = dict(zip(current.column("path").to_pylist(), current.column("size_bytes").to_pylist()))
    damaged = len(scan.problems)
    for path, size in sorted(sizes.items()):
        scan.data_files += 1
        info = fs.get_file_info(f"{root}/{rel_dir}/{path}")
        if info.type != pafs.FileType.File:
            scan.problems.append(Problem("missing", f"{rel_dir}/{path}", f"data file of {spec.name} "
                                         f"v{table.version()} is missing: the table cannot be read"))
        elif info.size != size:
            scan.problems.append(Problem("corrupt", f"{rel_dir}/{path}", f"data file of {spec.name} "
                                         f"v{table.version()} has {info.size} bytes; the log recorded {size}"))
    for rel in _files_under(fs, root, rel_dir):
        inside = rel[len(rel_dir) + 1:]
        if inside in ever or (inside.startswith("_delta_log/") and not _LOG_TEMP.search(inside)):
            continue
        scan.problems.append(Problem("orphan", rel, _orphan_reason(rel, "no commit of the Delta log names it")))
    if spec.file_columns:
        # rows are read only from a version whose data files are whole
        readable = schema_ok and len(scan.problems) == damaged
        _check_file_columns(catalog, spec, table, sorted(ever), set(sizes), readable, scan, registry_paths)


def _check_schema(spec: DatasetSpec, stored: pa.Schema, rel_dir: str, scan: _Scan) -> bool:
    declared = spec.schema
    missing = [n for n in declared.names if n not in stored.names]
    extra = [n for n in stored.names if n not in declared.names]
    retyped = [f"{n} is {stored.field(n).type}, declared {declared.field(n).type}" for n in declared.names
               if n in stored.names and not stored.field(n).type.equals(declared.field(n).type)]
    parts = ([f"lacks {', '.join(missing)}"] if missing else []) + (
        [f"has {', '.join(extra)}, not declared"] if extra else []) + retyped
    if parts:
        scan.problems.append(Problem("schema", rel_dir, f"table {spec.name} differs from data_catalog/catalog.yaml: "
                                     + "; ".join(parts)))
    return not parts


def _check_file_columns(catalog: Catalog, spec: DatasetSpec, table: DeltaTable, ever: list[str],
                        current_files: set[str], readable: bool, scan: _Scan, registry_paths: set[str]) -> None:
    fs, root = catalog._fs, catalog._fs_root
    rel_dir = f"tables/{spec.name}"
    wanted = [c for c in spec.file_columns]
    names = sorted({c.name for c in wanted} | {c.digest for c in wanted if c.digest not in (None, "name")})
    # every version's rows: a file an older version names is kept for time travel
    for path in ever:
        target = f"{root}/{rel_dir}/{path}"
        if path not in current_files and fs.get_file_info(target).type == pafs.FileType.NotFound:
            continue  # an old version's file that a vacuum removed: no version that can be read names its rows
        try:
            parquet = pq.ParquetFile(fs.open_input_file(target))
        except (OSError, pa.ArrowInvalid):
            scan.references_unknown = True  # missing or damaged: reported as damage when current
            continue
        present = [n for n in names if n in parquet.schema_arrow.names]
        for col in wanted:
            if col.name in present:
                scan.referenced.update(_under(col.file, p) for p in parquet.read(columns=[col.name])
                                       .column(col.name).to_pylist() if p)
    if not readable:
        return  # another declaration's rows, or a version with a damaged data file: reported above
    current = table.to_pyarrow_dataset().to_table(columns=names)
    for col in wanted:
        paths = current.column(col.name).to_pylist()
        digests = (current.column(col.digest).to_pylist() if col.digest not in (None, "name") else
                   [_stem(p) if p else None for p in paths])
        for path, digest in sorted({(p, d) for p, d in zip(paths, digests) if p}):
            rel = _under(col.file, path)
            if rel in registry_paths:
                continue
            problem = _check_file(fs, root, rel, digest, f"{spec.name}.{col.name}")
            scan.hashed += problem is None
            if problem is not None:
                scan.problems.append(problem)


def _check_file(fs: pafs.FileSystem, root: str, rel: str, digest: str | None, named_by: str) -> Problem | None:
    if not _inside(rel):
        return Problem("corrupt", rel, f"{named_by} names a path outside the catalog root")
    target = f"{root}/{rel}"
    if fs.get_file_info(target).type != pafs.FileType.File:
        return Problem("missing", rel, f"named by {named_by}, and not there")
    if digest:
        actual = _file_digest(fs, target)
        if actual != digest:
            return Problem("corrupt", rel, f"named by {named_by}: its bytes hash to {actual[:12]}, the row "
                                           f"recorded {digest[:12]} (truncated or overwritten)")
    return None


def _check_registry(catalog: Catalog, scan: _Scan) -> set[str]:
    """Replay the registry: a current pair whose file is gone is what a vehicle would fail to fetch."""
    if "prompt_registry" not in catalog.spec.datasets or catalog.version("prompt_registry") is None:
        return set()
    reported = set()
    for (rb, bb), stack in sorted(stacks(read_rows(catalog)).items()):
        if not stack or not stack[-1].path:
            continue
        rel = stack[-1].path
        problem = _check_file(catalog._fs, catalog._fs_root, rel, _stem(rel), "prompt_registry")
        if problem is not None:
            reported.add(rel)
            scan.problems.append(Problem("registry", rel, f"the current pair of roadblock {rb} (backbone "
                                                          f"{bb[:12]}), replayed from its decisions: "
                                                          f"{problem.reason}"))
    return reported


# ---------------------------------------------------------------------------------------------- the Delta log
def _data_files_ever(fs: pafs.FileSystem, table_dir: str) -> set[str]:
    """Every data file any commit added (relative to the table folder): older versions stay readable."""
    log_dir = f"{table_dir}/_delta_log"
    files: set[str] = set()
    infos = fs.get_file_info(pafs.FileSelector(log_dir, allow_not_found=True))
    for info in infos:
        base = info.base_name
        if base.endswith(".json") and base[:-5].isdigit():
            with fs.open_input_stream(info.path) as stream:
                for line in stream.read().decode().splitlines():
                    action = json.loads(line) if line.strip() else {}
                    if "add" in action:
                        files.add(unquote(action["add"]["path"]))
        elif base.endswith(".checkpoint.parquet"):
            # the log before a checkpoint may be cleaned up: the checkpoint lists what was live then
            adds = pq.read_table(fs.open_input_file(info.path), columns=["add"]).column("add").to_pylist()
            files.update(unquote(a["path"]) for a in adds if a)
    return files


def _lineages(table: DeltaTable) -> Iterator[dict]:
    for entry in table.history():
        raw = entry.get("clap_lineage")
        if raw:
            yield json.loads(raw)


# ---------------------------------------------------------------------------------------------------- helpers
def _files_under(fs: pafs.FileSystem, root: str, rel_dir: str) -> Iterable[str]:
    infos = fs.get_file_info(pafs.FileSelector(f"{root}/{rel_dir}", recursive=True, allow_not_found=True))
    return sorted(i.path[len(root) + 1:] for i in infos if i.type == pafs.FileType.File)


def _under(root_kind: str | None, path: str) -> str:
    return posixpath.normpath(f"{AUGMENTED_ROOT}/{path}" if root_kind == "augmented" else path)


def _inside(rel: str) -> bool:
    return not rel.startswith(("/", "../")) and rel != ".."


def _stem(path: str) -> str:
    return posixpath.basename(path).split(".")[0]


def _file_digest(fs: pafs.FileSystem, path: str) -> str:
    h = hashlib.sha256()
    with fs.open_input_stream(path) as stream:
        while chunk := stream.read(_HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def _orphan_reason(rel: str, why: str) -> str:
    base = posixpath.basename(rel)
    if base.endswith(".tmp") or base.startswith("_commit_"):
        return "the temporary file of a write that never finished"
    return why
