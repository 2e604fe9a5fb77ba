"""Planner weights as catalog artefacts: safetensors bytes at a content address plus a `planners` row.

A row records what rebuilds its backbone: the registered kind, its config, the weights the catalog holds (the whole
reference planner; for a VLM, the trajectory decoder trained on its frozen features) and, for a VLM, the local
folder its frozen weights are read from. The backbone hash covers every weight, so a prompt file trained against
one row is only ever applied to those weights (clap.planner.loading checks it on every load).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from datetime import datetime, timezone

import pyarrow as pa
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from clap.catalog import Catalog, FileRef, Lineage
from clap.errors import ClapError
from clap.hashing import canonical_safetensors


@dataclass(frozen=True, slots=True)
class PlannerRef:
    """A reference to a stored backbone, small enough to pass between tasks."""

    backbone_hash: str
    weights_path: str
    weights_sha256: str
    config_json: str
    kind: str = "reference"
    model_dir: str | None = None  # the local folder of a VLM's frozen weights; None for the reference planner

    @property
    def config(self) -> dict:
        return json.loads(self.config_json)


def save_planner(catalog: Catalog, kind: str, state: dict[str, torch.Tensor], config: dict, backbone_hash: str,
                 n_parameters: int, settings: dict, split: str, losses: list[float], seconds: float,
                 lineage: Lineage, model_dir: str | None = None, name: str | None = None) -> PlannerRef:
    """Store ``state`` (the weights the catalog keeps for this kind) and append the row that rebuilds it."""
    config_json = json.dumps(config, sort_keys=True)
    data = canonical_safetensors(st_save({k: v.detach().contiguous() for k, v in state.items()},
                                         metadata={"config": config_json, "kind": kind}))
    ref = catalog.put_file("planner_weights", data, "safetensors")
    out = PlannerRef(backbone_hash, ref.path, ref.digest, config_json, kind, model_dir)
    row = {
        "backbone_hash": [backbone_hash], "kind": [kind], "name": [name or kind], "config_json": [config_json],
        "settings_json": [json.dumps(settings, sort_keys=True)], "weights_path": [ref.path],
        "weights_sha256": [ref.digest], "model_dir": [model_dir], "n_parameters": [n_parameters],
        "train_split": [split], "train_losses": [losses], "train_seconds": [seconds],
        "trained_at": [datetime.now(timezone.utc).isoformat(timespec="microseconds")],
    }
    if not _already_stored(catalog, row):
        catalog.write_table("planners", pa.table(row), lineage, mode="append")
    return out


# what makes two rows the same training: the rest says when it ran and how long it took
_IDENTITY = ("backbone_hash", "kind", "name", "config_json", "settings_json", "weights_sha256", "model_dir",
             "train_split")


def _already_stored(catalog: Catalog, row: dict) -> bool:
    """Whether a row of the same training is in the table: a run killed after its commit, run again, trains the same
    weights (training is deterministic), and its row must not land twice."""
    if catalog.version("planners") is None:
        return False
    wanted = {k: row[k][0] for k in _IDENTITY}
    stored = catalog.read_table("planners", columns=list(_IDENTITY)).to_pylist()
    return any(all(r[k] == v for k, v in wanted.items()) for r in stored)


def stored_weights(catalog: Catalog, ref: PlannerRef) -> dict[str, torch.Tensor]:
    """The safetensors the catalog holds for ``ref``, checked against their recorded sha256."""
    data = catalog.read_file(FileRef("planner_weights", ref.weights_path, ref.weights_sha256, 0))
    if hashlib.sha256(data).hexdigest() != ref.weights_sha256:
        raise ClapError(f"planner weights {ref.weights_path} do not match their sha256 {ref.weights_sha256[:12]}")
    return st_load(data)


def latest_planner(catalog: Catalog, backbone_hash: str | None = None, kind: str | None = None) -> PlannerRef:
    """The newest planner in the catalog, or the newest of ``kind``, or the one with ``backbone_hash`` (a prefix is
    enough)."""
    if catalog.version("planners") is None:
        raise ClapError(f"no planner in the catalog at {catalog.root}; run `clap planner train` first")
    rows = catalog.read_table("planners").to_pylist()
    if backbone_hash:
        rows = [r for r in rows if r["backbone_hash"].startswith(backbone_hash)]
        if not rows:
            raise ClapError(f"no planner with hash {backbone_hash!r} in the catalog at {catalog.root}")
    if kind:
        rows = [r for r in rows if r["kind"] == kind]
        if not rows:
            raise ClapError(f"no {kind} planner in the catalog at {catalog.root}; train one with "
                            f"`clap planner train --backbone {kind}`")
    r = max(rows, key=lambda row: row["trained_at"])  # a table scan returns rows in no set order
    return PlannerRef(r["backbone_hash"], r["weights_path"], r["weights_sha256"], r["config_json"], r["kind"],
                      r["model_dir"])
