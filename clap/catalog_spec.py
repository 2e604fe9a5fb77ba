"""Declarations of the catalog's datasets, read from ``data_catalog/catalog.yaml``.

The spec is the single place a dataset's shape is written down; the catalog
uses it to refuse undeclared datasets and columns and to cast every write to
the declared Arrow schema.
"""

from __future__ import annotations

import difflib
import re
import types
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Literal, Mapping

import pyarrow as pa
import yaml

from clap.errors import CatalogError

_SCALARS: dict[str, pa.DataType] = {
    "string": pa.string(),
    "bool": pa.bool_(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "float32": pa.float32(),
    "float64": pa.float64(),
}
_LIST = re.compile(r"^list<(.+)>$")


def arrow_type(type_name: str) -> pa.DataType:
    """Arrow type of a spec type name such as ``float64`` or ``list<list<float64>>``."""
    name = type_name.strip()
    if name in _SCALARS:
        return _SCALARS[name]
    match = _LIST.match(name)
    if match:
        return pa.list_(arrow_type(match.group(1)))
    raise CatalogError(f"unknown column type {type_name!r}; expected one of {sorted(_SCALARS)} or list<T>")


# where a column that names a file has it: relative to the catalog root, or to <catalog>/augmented/
FILE_ROOTS = ("catalog", "augmented")


@dataclass(frozen=True, slots=True)
class ColumnSpec:
    name: str
    type: str
    nullable: bool = True
    doc: str = ""
    file: str | None = None  # the column holds a path under this root (FILE_ROOTS); clap doctor checks it
    digest: str | None = None  # the file's sha256: another column's name, or "name" (the file's stem is its digest)

    def __post_init__(self) -> None:
        arrow_type(self.type)
        if self.file is not None and self.file not in FILE_ROOTS:
            raise CatalogError(f"column {self.name!r}: file must be one of {FILE_ROOTS}, not {self.file!r}")
        if self.digest is not None and self.file is None:
            raise CatalogError(f"column {self.name!r}: digest needs file")

    @property
    def arrow(self) -> pa.Field:
        return pa.field(self.name, arrow_type(self.type), nullable=self.nullable)


@dataclass(frozen=True, slots=True)
class DatasetSpec:
    name: str
    kind: Literal["table", "files"]
    description: str
    producer: str
    columns: tuple[ColumnSpec, ...] = ()
    partition_by: tuple[str, ...] = ()
    # files: work a later run finishes (answers paid for and not yet committed): no commit names them, and clap
    # doctor never calls them orphans
    pending: bool = False

    def __post_init__(self) -> None:
        if self.kind not in ("table", "files"):
            raise CatalogError(f"dataset {self.name!r}: kind must be 'table' or 'files', not {self.kind!r}")
        if self.pending and self.kind != "files":
            raise CatalogError(f"dataset {self.name!r}: only files can be pending")
        if self.kind == "table" and not self.columns:
            raise CatalogError(f"dataset {self.name!r}: a table must declare its columns")
        names = [c.name for c in self.columns]
        if len(set(names)) != len(names):
            raise CatalogError(f"dataset {self.name!r}: duplicate column names in {names}")
        for p in self.partition_by:
            if p not in names:
                raise CatalogError(f"dataset {self.name!r}: partition column {p!r} is not a declared column")

    @property
    def schema(self) -> pa.Schema:
        return pa.schema([c.arrow for c in self.columns])

    @property
    def column_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.columns)

    @property
    def file_columns(self) -> tuple[ColumnSpec, ...]:
        return tuple(c for c in self.columns if c.file is not None)


_DATASET_KEYS = {"kind", "description", "producer", "columns", "partition_by", "pending"}
_COLUMN_KEYS = {"name", "type", "nullable", "doc", "file", "digest"}


@dataclass(frozen=True, slots=True)
class CatalogSpec:
    datasets: Mapping[str, DatasetSpec]

    def __reduce__(self):
        # a read-only mapping does not pickle; a catalog sent to another process carries a plain copy
        return (CatalogSpec, (dict(self.datasets),))

    def get(self, name: str) -> DatasetSpec:
        try:
            return self.datasets[name]
        except KeyError:
            raise CatalogError(unknown_name_message("dataset", name, self.datasets)) from None

    @classmethod
    def load(cls, path: str | Path) -> "CatalogSpec":
        """The spec the file at ``path`` holds. Every Catalog reads it, hundreds of times in one refresh: a text
        seen before is parsed once per process (the pure-Python YAML parser took 65 ms of each)."""
        return _parse(str(path), Path(path).read_text())


# YAML's C parser where PyYAML was built with it: the same documents, a tenth of the time
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


@lru_cache(maxsize=8)
def _parse(path: str, text: str) -> CatalogSpec:
    raw = yaml.load(text, Loader=_YAML_LOADER)  # a safe loader, C or Python: no object construction
    if not isinstance(raw, dict) or not isinstance(raw.get("datasets"), dict):
        raise CatalogError(f"{path}: expected a mapping with a 'datasets' mapping")
    datasets = {}
    for name, body in raw["datasets"].items():
        if not isinstance(body, dict):
            raise CatalogError(f"{path}: dataset {name!r} must be a mapping")
        extra = set(body) - _DATASET_KEYS
        if extra:
            raise CatalogError(f"{path}: dataset {name!r} has unknown keys {sorted(extra)}; allowed {sorted(_DATASET_KEYS)}")
        columns = []
        for col in body.get("columns", []) or []:
            if not isinstance(col, dict) or set(col) - _COLUMN_KEYS or "name" not in col or "type" not in col:
                raise CatalogError(f"{path}: dataset {name!r}: bad column entry {col!r}; expected keys {sorted(_COLUMN_KEYS)}")
            columns.append(ColumnSpec(**col))
        for col in columns:
            if col.digest not in (None, "name") and col.digest not in {c.name for c in columns}:
                raise CatalogError(f"{path}: dataset {name!r}: column {col.name!r} takes its digest from "
                                   f"{col.digest!r}, which is not a column")
        datasets[name] = DatasetSpec(
            name=name,
            kind=body.get("kind", ""),
            description=str(body.get("description", "")),
            producer=str(body.get("producer", "")),
            columns=tuple(columns),
            partition_by=tuple(body.get("partition_by", []) or []),
            pending=body.get("pending", False) is True,
        )
    # one parsed spec is shared by every catalog of the process: read-only, so no caller can change another's
    return CatalogSpec(datasets=types.MappingProxyType(datasets))


def unknown_name_message(what: str, name: str, known) -> str:
    """``unknown dataset 'frame'; did you mean 'frames'?`` (or the list of known names)."""
    close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    if close:
        return f"unknown {what} {name!r}; did you mean {close[0]!r}?"
    return f"unknown {what} {name!r}; known: {', '.join(sorted(known))}"
