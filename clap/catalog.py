"""The data catalog: declared datasets over versioned Delta Lake tables and content-addressed files.

Layout under the root URI (a local path or an object-store URI; both go through
the same code path, pyarrow's filesystem layer for files and delta-rs for tables):

    <root>/tables/<name>/            Delta Lake table, one atomic commit per write
    <root>/files/<name>/<aa>/<digest>.<ext>   content-addressed files

Every table commit carries the writer's lineage (producer, code version, config
hash, input dataset versions, prompt hashes) as commit metadata, so ``history``
and ``show`` can say where each version came from. Readers always see one whole
committed version: Delta writes data files first and makes them visible with a
single atomic log entry, so a writer that dies mid-write leaves only
unreferenced files behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
import uuid
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.fs as pafs
import pyarrow.parquet as pq
from deltalake import CommitProperties, DeltaTable, WriterProperties, write_deltalake

import data_catalog
from clap.catalog_spec import CatalogSpec, DatasetSpec
from clap.errors import CatalogError, disk_full, is_disk_full
from clap.faults import commit_point
from clap.hashing import bytes_digest

DEFAULT_ROOT = "./data"
AUGMENTED_ROOT = "augmented"  # edited images mirror sensor_blobs/<split>/... under <catalog>/augmented/<split>/...
_LINEAGE_KEY = "clap_lineage"
_COMMIT_KEY = "clap_commit_id"
_MAINTENANCE = {"OPTIMIZE", "VACUUM START", "VACUUM END", "CREATE CHECKPOINT"}  # never change a table's rows
# One process-wide lock: instance ids are created rarely and the critical section is tiny.
_INSTANCE_ID_LOCK = threading.Lock()


@dataclass(frozen=True, slots=True)
class Lineage:
    """Where a committed version came from; stored as JSON in the Delta commit."""

    producer: str  # "tasks.ingest.commit_ingest"
    code_version: str
    config_hash: str
    inputs: Mapping[str, Any] = field(default_factory=dict)  # dataset name -> version, or source -> fingerprint
    instruction_hashes: Mapping[str, str] = field(default_factory=dict)
    content_key: str = ""  # hash of everything that determines the written rows; equal keys mean equal data
    partition: Mapping[str, str] = field(default_factory=dict)  # the partition this commit replaced, if any
    # catalog-relative paths of the staged files (shards) this commit was built from: clap doctor keeps them, and
    # calls a staged file that no commit names an orphan
    staged: tuple[str, ...] = ()
    extra: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "Lineage":
        values = json.loads(text)
        if "prompt_hashes" in values:  # the name commits of clap before 2026-12-24 used for the instruction hashes
            values["instruction_hashes"] = values.pop("prompt_hashes")
        return cls(**values)


@dataclass(frozen=True, slots=True)
class CommitRecord:
    version: int
    timestamp: datetime
    operation: str
    mode: str
    predicate: str | None
    rows_added: int | None
    lineage: Lineage | None
    commit_id: str | None = None
    # how often delta-rs tried this commit again after another writer took the version it read first (its
    # conflict check found the two compatible); None for a commit that does not record it
    retries: int | None = None


@dataclass(frozen=True, slots=True)
class FileRef:
    """A content-addressed file: ``path`` is relative to the catalog root."""

    dataset: str
    path: str
    digest: str  # sha256 of the bytes
    size: int


@dataclass(frozen=True, slots=True)
class DatasetSummary:
    name: str
    kind: str
    version: int | None
    rows: int | None
    description: str


def _normalise_root(root: str | os.PathLike) -> str:
    text = os.fspath(root)
    if "://" in text:
        return text.rstrip("/")
    return str(Path(text).expanduser().resolve())


class Catalog:
    """Declared datasets at one root URI."""

    def __init__(
        self,
        root: str | os.PathLike = DEFAULT_ROOT,
        spec: CatalogSpec | None = None,
        storage_options: Mapping[str, str] | None = None,
    ) -> None:
        self.root = _normalise_root(root)
        self.spec = spec if spec is not None else CatalogSpec.load(str(data_catalog.spec_path()))
        self.storage_options = dict(storage_options or {})
        self._fs, self._fs_root = pafs.FileSystem.from_uri(self.root)

    # ------------------------------------------------------------------ tables
    def table_uri(self, name: str) -> str:
        self._table_spec(name)
        return f"{self.root}/tables/{name}"

    def _table_spec(self, name: str) -> DatasetSpec:
        spec = self.spec.get(name)
        if spec.kind != "table":
            raise CatalogError(f"dataset {name!r} is declared as {spec.kind}, not a table")
        return spec

    def _delta(self, name: str, version: int | None = None) -> DeltaTable | None:
        uri = self.table_uri(name)
        if not DeltaTable.is_deltatable(uri, storage_options=self.storage_options or None):
            if version is not None:
                raise CatalogError(f"dataset {name!r} has no versions yet; cannot read version {version}")
            return None
        try:
            return DeltaTable(uri, version=version, storage_options=self.storage_options or None)
        except Exception as exc:  # delta-rs raises its own error types for a missing version
            latest = DeltaTable(uri, storage_options=self.storage_options or None).version()
            raise CatalogError(f"dataset {name!r} has no version {version} (latest is {latest}): {exc}") from None

    def _check_schema(self, name: str, table: DeltaTable, spec: DatasetSpec) -> None:
        """A table written under another declaration of its columns cannot be read or extended as declared now."""
        stored = {f.name for f in table.schema().fields}
        missing, extra = sorted(set(spec.column_names) - stored), sorted(stored - set(spec.column_names))
        if missing or extra:
            change = "; ".join(part for part in (f"lacks {', '.join(missing)}" if missing else "",
                                                 f"has {', '.join(extra)} no longer declared" if extra else "") if part)
            raise CatalogError(f"table {name!r} at {self.table_uri(name)} was written with other columns than "
                               f"data_catalog/catalog.yaml declares ({change}): the catalog predates this version of "
                               "clap; write a new catalog (another --catalog or --workdir) or remove this one")

    def version(self, name: str) -> int | None:
        """Latest committed version, or None when the table was never written."""
        table = self._delta(name)
        return None if table is None else table.version()

    def write_table(
        self,
        name: str,
        data: pa.Table | pa.RecordBatchReader | Iterable[pa.RecordBatch],
        lineage: Lineage,
        *,
        mode: Literal["overwrite", "append"] = "overwrite",
        replace_where: Mapping[str, str] | None = None,
        target_file_size: int | None = None,
        max_row_group_rows: int | None = None,
    ) -> int:
        """Write ``data`` as one atomic commit and return the new version.

        ``replace_where`` (``{"split": "trainval"}``) replaces only the rows of
        that partition; the rest of the table is kept. Columns must be exactly
        the declared ones; they are cast to the declared types.
        ``target_file_size`` (bytes of Parquet) and ``max_row_group_rows`` bound
        what the writer buffers: delta-rs keeps a file's open row group in
        memory until one of them is reached, and text columns compress so well
        that 100 MiB of Parquet can be a whole split's worth of rows.
        """
        spec = self._table_spec(name)
        problems: list[CatalogError] = []
        reader = self._validated_reader(spec, data, problems)
        predicate = None
        if replace_where:
            if mode != "overwrite":
                raise CatalogError("replace_where needs mode='overwrite'")
            unknown = set(replace_where) - set(spec.column_names)
            if unknown:
                raise CatalogError(f"dataset {name!r}: replace_where names undeclared columns {sorted(unknown)}")
            predicate = " AND ".join(f"{k} = '{_sql_str(v)}'" for k, v in sorted(replace_where.items()))
        existing = self._delta(name)
        if existing is not None:
            self._check_schema(name, existing, spec)
        commit_id = uuid.uuid4().hex
        try:
            self._write_delta(name, spec, reader, mode, predicate, target_file_size, max_row_group_rows, lineage,
                              commit_id)
            # committed, and the caller does not know it yet: a rerun must find the commit by its content key
            commit_point(f"table:{name}:committed")
        except Exception as exc:
            # A refusal raised while streaming reaches us wrapped in a DeltaError;
            # the caller should see the refusal itself. Nothing was committed.
            if problems:
                raise problems[0] from None
            if is_disk_full(exc):
                raise disk_full(self.table_uri(name), f"a new version of table {name!r}") from exc
            raise
        # the version this commit got (another writer may have committed right after it)
        for record in self.history(name):
            if record.commit_id == commit_id:
                return record.version
        raise CatalogError(f"dataset {name!r}: the commit {commit_id} is not in the table's history")

    def _write_delta(self, name, spec, reader, mode, predicate, target_file_size, max_row_group_rows, lineage,
                     commit_id) -> None:
        write_deltalake(
            self.table_uri(name),
            reader,
            partition_by=list(spec.partition_by) or None,
            mode=mode,
            predicate=predicate,
            target_file_size=target_file_size,
            writer_properties=WriterProperties(max_row_group_size=max_row_group_rows) if max_row_group_rows else None,
            storage_options=self.storage_options or None,
            commit_properties=CommitProperties(custom_metadata={_LINEAGE_KEY: lineage.to_json(), _COMMIT_KEY: commit_id}),
        )

    def _validated_reader(self, spec: DatasetSpec, data, problems: list[CatalogError]) -> pa.RecordBatchReader:
        if isinstance(data, pa.Table):
            schema, batches = data.schema, data.to_batches()
        elif isinstance(data, pa.RecordBatchReader):
            schema, batches = data.schema, data
        else:
            iterator = iter(data)
            try:
                first = next(iterator)
            except StopIteration:
                raise CatalogError(f"dataset {spec.name!r}: no batches given; pass an empty pa.Table for no rows") from None
            schema = first.schema
            batches = _chain([first], iterator)
        given = list(schema.names)
        undeclared = [c for c in given if c not in spec.column_names]
        if undeclared:
            raise CatalogError(
                f"dataset {spec.name!r}: undeclared columns {undeclared}; declare them in data_catalog/catalog.yaml"
            )
        missing = [c for c in spec.column_names if c not in given]
        if missing:
            raise CatalogError(f"dataset {spec.name!r}: missing declared columns {missing}")
        target = spec.schema
        required = [c.name for c in spec.columns if not c.nullable]

        def cast_batches() -> Iterator[pa.RecordBatch]:
            for batch in batches:
                batch = batch.select(list(spec.column_names))
                for col in required:
                    nulls = batch.column(col).null_count
                    if nulls:
                        problems.append(CatalogError(
                            f"dataset {spec.name!r}: column {col!r} has {nulls} nulls but is declared non-nullable"))
                        raise problems[-1]
                try:
                    yield batch.cast(target)
                except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
                    problems.append(CatalogError(f"dataset {spec.name!r}: cannot cast to the declared types: {exc}"))
                    raise problems[-1] from None
            # delta-rs holds every row and may have written data files; no log entry names them yet
            commit_point(f"table:{spec.name}:streamed")

        return pa.RecordBatchReader.from_batches(target, cast_batches())

    def scan(self, name: str, version: int | None = None) -> pads.Dataset:
        """A pyarrow dataset over one whole version (streamable, filterable)."""
        table = self._delta(name, version)
        if table is None:
            raise CatalogError(f"dataset {name!r} has not been written yet under {self.root}")
        # to_pyarrow_dataset, not to_pyarrow_table: with deltalake 1.7 the latter's
        # default engine aborts the interpreter at exit (see docs/design.md).
        return table.to_pyarrow_dataset()

    def read_table(
        self,
        name: str,
        version: int | None = None,
        columns: list[str] | None = None,
        filter: pads.Expression | None = None,
    ) -> pa.Table:
        spec = self._table_spec(name)
        delta = self._delta(name, version)
        if delta is None:
            raise CatalogError(f"dataset {name!r} has not been written yet under {self.root}")
        self._check_schema(name, delta, spec)
        table = delta.to_pyarrow_dataset().to_table(columns=columns, filter=filter)
        wanted = columns or list(spec.column_names)
        return table.select(wanted).cast(pa.schema([spec.schema.field(c) for c in wanted]))

    def history(self, name: str) -> list[CommitRecord]:
        """Commits, newest first."""
        table = self._delta(name)
        if table is None:
            return []
        tries = 10
        for _ in range(tries):
            # delta-rs 1.7 lists every commit in the log but numbers them down from the version the table was
            # loaded at: a commit that lands in between shifts every number by one. Read again until no commit
            # landed before the listing, which the table's version after it shows.
            loaded = table.version()
            entries = list(table.history())
            table.update_incremental()
            if table.version() == loaded:
                break
        else:
            raise CatalogError(f"dataset {name!r}: its history kept changing while it was read "
                               f"({tries} tries); writers are committing faster than it can be listed")
        records = []
        for entry in entries:
            raw = entry.get(_LINEAGE_KEY)
            params = entry.get("operationParameters") or {}
            metrics = entry.get("operationMetrics") or {}
            records.append(
                CommitRecord(
                    version=int(entry["version"]),
                    timestamp=datetime.fromtimestamp(entry["timestamp"] / 1000, tz=timezone.utc),
                    operation=str(entry.get("operation", "")),
                    mode=str(params.get("mode", "")),
                    predicate=params.get("predicate"),
                    rows_added=metrics.get("num_added_rows"),
                    lineage=Lineage.from_json(raw) if raw else None,
                    commit_id=entry.get(_COMMIT_KEY),
                    retries=metrics.get("num_retries"),
                )
            )
        return sorted(records, key=lambda r: r.version, reverse=True)

    def lineage(self, name: str, version: int | None = None) -> Lineage | None:
        history = self.history(name)
        if not history:
            raise CatalogError(f"dataset {name!r} has not been written yet under {self.root}")
        wanted = history[0].version if version is None else version
        for record in history:
            if record.version == wanted:
                return record.lineage
        raise CatalogError(f"dataset {name!r} has no version {version} (latest is {history[0].version})")

    def latest_commit_for(self, name: str, partition: Mapping[str, str]) -> CommitRecord | None:
        """The newest commit that replaced exactly ``partition``, if no later commit may have changed its rows.

        Used for idempotent reruns: a later commit without lineage (written outside
        clap), a whole-table write, or one over an overlapping partition ends the
        search with None, so the caller writes again rather than trusting stale rows.
        """
        wanted = dict(partition)
        for record in self.history(name):
            if record.lineage is None:
                if record.operation in _MAINTENANCE:
                    continue
                return None
            theirs = dict(record.lineage.partition)
            if theirs == wanted:
                return record
            disjoint = any(k in theirs and theirs[k] != v for k, v in wanted.items())
            if not theirs or not disjoint:
                return None
        return None

    def export(self, name: str, out: str | os.PathLike, version: int | None = None) -> int:
        """Write one version as a plain Parquet file (atomically); returns the row count."""
        spec = self._table_spec(name)
        dataset = self.scan(name, version)
        out_path = Path(out).expanduser().resolve()
        out_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = out_path.with_name(f".{out_path.name}.{uuid.uuid4().hex}.tmp")
        rows = 0
        try:
            with pq.ParquetWriter(tmp, spec.schema) as writer:
                for batch in dataset.to_batches(columns=list(spec.column_names)):
                    writer.write_batch(batch.cast(spec.schema))
                    rows += batch.num_rows
            os.replace(tmp, out_path)
        finally:
            if tmp.exists():
                tmp.unlink()
        return rows

    def summaries(self) -> list[DatasetSummary]:
        out = []
        for name, spec in sorted(self.spec.datasets.items()):
            version = rows = None
            if spec.kind == "table":
                table = self._delta(name)
                if table is not None:
                    version = table.version()
                    rows = table.to_pyarrow_dataset().count_rows()
            out.append(DatasetSummary(name, spec.kind, version, rows, spec.description))
        return out

    # ---------------------------------------------------------------- identity
    def instance_id(self) -> str:
        """A random id made when the catalog root is first used.

        Cache keys include it, so a cached task never hands out references to
        files of a catalog that was deleted and created again at the same URI.
        The first use is often concurrent (ingestion computes cache keys in
        worker threads), so exactly one writer's id may win and every caller
        must read that one back.
        """
        path = f"{self._fs_root}/_clap_catalog_id"
        existing = self._read_instance_id(path)
        if existing is not None:
            return existing
        with _INSTANCE_ID_LOCK:
            existing = self._read_instance_id(path)
            if existing is not None:
                return existing
            self._fs.create_dir(self._fs_root, recursive=True)
            tmp = f"{path}.{uuid.uuid4().hex}.tmp"
            with self._fs.open_output_stream(tmp) as stream:
                stream.write(uuid.uuid4().hex.encode())
            linked = False
            if isinstance(self._fs, pafs.LocalFileSystem):
                # A hard link never replaces an existing name, so of two
                # processes racing here the first one's id stands.
                try:
                    os.link(tmp, path)
                    linked = True
                except FileExistsError:
                    linked = True
                except OSError:  # a file system without hard links: as below
                    pass
                if linked:
                    os.unlink(tmp)
            if not linked:
                # No create-if-absent here (object stores, some network mounts):
                # the lock covers threads of this process; processes racing on a
                # brand-new catalog can still disagree once.
                if self._fs.get_file_info(path).type == pafs.FileType.NotFound:
                    self._fs.move(tmp, path)
                else:
                    self._fs.delete_file(tmp)
        result = self._read_instance_id(path)
        if result is None:
            raise CatalogError(f"{path} vanished right after it was created")
        return result

    def _read_instance_id(self, path: str) -> str | None:
        try:
            with self._fs.open_input_stream(path) as stream:
                return stream.read().decode().strip()
        except FileNotFoundError:
            return None

    # ------------------------------------------------------------------- files
    def _files_spec(self, dataset: str) -> DatasetSpec:
        spec = self.spec.get(dataset)
        if spec.kind != "files":
            raise CatalogError(f"dataset {dataset!r} is declared as {spec.kind}, not files")
        return spec

    def put_file(self, dataset: str, data: bytes, ext: str) -> FileRef:
        """Store ``data`` at its content address; writing the same bytes twice is a no-op."""
        self._files_spec(dataset)
        digest = bytes_digest(data)
        rel = f"files/{dataset}/{digest[:2]}/{digest}.{ext.lstrip('.')}"
        final = f"{self._fs_root}/{rel}"
        if self._fs.get_file_info(final).type == pafs.FileType.NotFound:
            parent = final.rsplit("/", 1)[0]
            self._fs.create_dir(parent, recursive=True)
            tmp = f"{parent}/.{digest}.{uuid.uuid4().hex}.tmp"
            try:
                with self._fs.open_output_stream(tmp) as stream:
                    stream.write(data)
            except OSError as exc:
                with contextlib.suppress(OSError):  # a short temporary file would only be an orphan
                    self._fs.delete_file(tmp)
                if is_disk_full(exc):
                    raise disk_full(final, f"a file of {dataset!r} ({len(data):,} bytes)") from exc
                raise
            commit_point(f"files:{dataset}:written")  # whole under a temporary name, not yet at its address
            # Rename is atomic on a local filesystem; on object stores the final
            # name only ever holds these exact bytes, so a racing copy is harmless.
            self._fs.move(tmp, final)
            commit_point(f"files:{dataset}:renamed")
        return FileRef(dataset=dataset, path=rel, digest=digest, size=len(data))

    def read_file(self, ref: FileRef) -> bytes:
        path = f"{self._fs_root}/{ref.path}"
        try:
            with self._fs.open_input_stream(path) as stream:
                return stream.read()
        except FileNotFoundError:
            raise CatalogError(f"catalog file {ref.path} (dataset {ref.dataset!r}) is missing under {self.root}") from None

    def has_file(self, ref: FileRef) -> bool:
        return self._fs.get_file_info(f"{self._fs_root}/{ref.path}").type == pafs.FileType.File


def _chain(first: list, rest: Iterator) -> Iterator:
    yield from first
    yield from rest


def _sql_str(value: str) -> str:
    return str(value).replace("'", "''")
