"""Stage one log's rows as content-addressed shards, then commit a split's shards as table versions.

Staging lets the per-log work be cached and retried on its own: a per-log task
returns only a ``StagedLog`` reference, and the commit streams the shards one
log at a time into Delta, so memory stays bounded by one log.

The commit is idempotent: each table commit records a content key (the shard
digests, config hash and code version); when a table's newest commit for this
partition already has that key, nothing is written. A crash between two table
commits is mended by the next run, which writes only the tables still behind.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from clap.catalog import Catalog, FileRef, Lineage
from clap.hashing import combine, stable_hash
from clap.navsim.discover import LogRef
from clap.navsim.ingest import LogTables, ingest_log, quarantine_table
from clap.navsim.reader import QuarantineEntry
from clap.navsim.roadblocks import RoadblockStrategy
from clap.navsim.settings import IngestSettings

# annotations before samples: a prompt job's cache key is made of the samples commit's log keys, so once samples
# name a log its scene must already be committed (a kill between the two must not let jobs score without it)
INGEST_TABLES = ("quarantine", "frames", "annotations", "samples", "routes")
SHARD_DATASET = "ingest_shards"
# delta-rs keeps a data file's open row group in memory until the file reaches
# its target size. Frame rows are mostly paths that compress ~10x, so the default
# (100 MiB of Parquet) buffers a whole split; these bounds keep the commit's peak
# flat as the split grows (docs/benchmarks.md: 341 MiB at 20k frames, 355 at 100k).
COMMIT_ROW_GROUP_ROWS = 8192
COMMIT_FILE_BYTES = 4 * 2**20


@dataclass(frozen=True, slots=True)
class StagedLog:
    log_name: str
    fingerprint: str
    shards: tuple[tuple[str, FileRef], ...]  # (table name, shard file)
    n_raw_frames: int
    n_frames: int
    n_samples: int
    n_routes: int
    n_quarantined: int

    def shard(self, table: str) -> FileRef:
        return dict(self.shards)[table]


@dataclass(frozen=True, slots=True)
class IngestCommit:
    split: str
    content_key: str
    versions: dict[str, int]  # table -> version holding this split's rows
    written: tuple[str, ...]  # tables that got a new version in this call (empty on an unchanged rerun)
    n_logs: int
    n_raw_frames: int
    n_frames: int
    n_samples: int
    n_routes: int
    n_quarantined: int


def ingest_config_hash(settings: IngestSettings, strategy: RoadblockStrategy) -> str:
    """Settings that shape the rows; the geofence enters by content, not by path."""
    fields = dataclasses.asdict(settings)
    fields.pop("geofence")
    return stable_hash(fields, strategy.fingerprint())


def _parquet_bytes(table: pa.Table) -> bytes:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="zstd")
    return sink.getvalue().to_pybytes()


def stage_tables(catalog: Catalog, log: LogRef, tables: LogTables) -> StagedLog:
    shards = tuple((name, catalog.put_file(SHARD_DATASET, _parquet_bytes(t), "parquet")) for name, t in tables.items().items())
    return StagedLog(
        log_name=log.log_name,
        fingerprint=log.fingerprint,
        shards=shards,
        n_raw_frames=tables.n_raw_frames,
        n_frames=tables.frames.num_rows,
        n_samples=tables.samples.num_rows,
        n_routes=tables.routes.num_rows,
        n_quarantined=tables.quarantine.num_rows,
    )


def stage_log(catalog: Catalog, log: LogRef, settings: IngestSettings, strategy: RoadblockStrategy) -> StagedLog:
    """Ingest one log and store its rows as shards in the catalog."""
    tables = ingest_log(log.path, Path(log.navsim_root), settings, strategy)
    return stage_tables(catalog, log, tables)


def _shard_batches(catalog: Catalog, staged: list[StagedLog], table: str, schema: pa.Schema) -> Iterator[pa.RecordBatch]:
    for log in staged:
        data = catalog.read_file(log.shard(table))
        shard = pq.read_table(pa.BufferReader(data)).select(schema.names).cast(schema)
        yield from shard.to_batches()


def commit_ingest(
    catalog: Catalog,
    staged: list[StagedLog],
    settings: IngestSettings,
    config_hash: str,
    code_version: str,
    navsim_root: str,
    inbox: str | None = None,
    shadowed: tuple[QuarantineEntry, ...] = (),
) -> IngestCommit:
    """Commit the split's staged logs (the sources' and an inbox's) as one version of each ingest table;
    ``shadowed`` are inbox logs left out for a name clash, recorded as quarantine rows of their own."""
    staged = sorted(staged, key=lambda s: s.log_name)
    shadowed_rows = quarantine_table(list(shadowed), settings.split)
    content_key = combine(
        [config_hash, code_version] + [f"{s.log_name}:{d.digest}" for s in staged for _, d in s.shards]
        + [f"shadowed:{e.source}:{e.reason}" for e in shadowed]
    )
    inputs = {f"navsim_logs/{settings.split}": combine(f"{s.log_name}:{s.fingerprint}" for s in staged)}
    counts = dict(
        n_logs=len(staged),
        n_raw_frames=sum(s.n_raw_frames for s in staged),
        n_frames=sum(s.n_frames for s in staged),
        n_samples=sum(s.n_samples for s in staged),
        n_routes=sum(s.n_routes for s in staged),
        n_quarantined=sum(s.n_quarantined for s in staged) + len(shadowed),
    )
    versions, written = {}, []
    for table in INGEST_TABLES:
        partition = {"split": settings.split}
        if table == "quarantine":
            partition = {"stage": "ingest", "split": settings.split}
        previous = catalog.latest_commit_for(table, partition)
        if previous is not None and previous.lineage.content_key == content_key:
            versions[table] = previous.version
            continue
        lineage = Lineage(
            producer="tasks.ingest.commit",
            code_version=code_version,
            config_hash=config_hash,
            inputs=inputs,
            content_key=content_key,
            partition=partition,
            staged=tuple(d.path for s in staged for _, d in s.shards),
            # each log's own key: what a roadblock's content key is made of (clap/partition/inputs.py), so a new
            # log changes the keys of the roadblocks it drives through and no other
            extra={"navsim_root": navsim_root, **({"inbox": inbox} if inbox else {}), "strategy": settings.strategy,
                   **counts,
                   "log_keys": {s.log_name: combine(d.digest for _, d in s.shards) for s in staged}},
        )
        schema = _shard_schema(catalog.spec.get(table).schema)
        batches = _shard_batches(catalog, staged, table, schema)
        if table == "quarantine" and shadowed:
            batches = itertools.chain(batches, shadowed_rows.select(schema.names).cast(schema).to_batches())
        reader = pa.RecordBatchReader.from_batches(schema, batches)
        versions[table] = catalog.write_table(
            table, reader, lineage, replace_where=partition,
            target_file_size=COMMIT_FILE_BYTES, max_row_group_rows=COMMIT_ROW_GROUP_ROWS,
        )
        written.append(table)
    return IngestCommit(split=settings.split, content_key=content_key, versions=versions, written=tuple(written), **counts)


def _shard_schema(declared: pa.Schema) -> pa.Schema:
    # Shards are written from the same column builders as the declaration, but
    # Parquet round trips drop non-null flags; compare on names and types only.
    return pa.schema([pa.field(f.name, f.type) for f in declared])
