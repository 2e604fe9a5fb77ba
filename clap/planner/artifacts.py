"""Planner weights as catalog artefacts: safetensors bytes at a content address plus a `planners` row."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import pyarrow as pa
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from clap.catalog import Catalog, FileRef, Lineage
from clap.errors import ClapError
from clap.planner.reference import PlannerConfig, ReferencePlanner, count_parameters


@dataclass(frozen=True, slots=True)
class PlannerRef:
    """A reference to stored weights, small enough to pass between tasks."""

    backbone_hash: str
    weights_path: str
    weights_sha256: str
    config_json: str

    @property
    def config(self) -> PlannerConfig:
        raw = json.loads(self.config_json)
        return PlannerConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})


def save_planner(catalog: Catalog, model: ReferencePlanner, name: str, settings: dict, split: str,
                 losses: list[float], seconds: float, lineage: Lineage) -> PlannerRef:
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    data = st_save(state, metadata={"config": json.dumps(model.cfg.to_dict(), sort_keys=True)})
    ref = catalog.put_file("planner_weights", data, "safetensors")
    out = PlannerRef(model.weights_hash(), ref.path, ref.digest, json.dumps(model.cfg.to_dict(), sort_keys=True))
    row = {
        "backbone_hash": [out.backbone_hash], "name": [name], "config_json": [out.config_json],
        "settings_json": [json.dumps(settings, sort_keys=True)], "weights_path": [ref.path],
        "weights_sha256": [ref.digest], "n_parameters": [count_parameters(model)], "train_split": [split],
        "train_losses": [losses], "train_seconds": [seconds],
    }
    catalog.write_table("planners", pa.table(row), lineage, mode="append")
    return out


def load_planner(catalog: Catalog, ref: PlannerRef) -> ReferencePlanner:
    data = catalog.read_file(FileRef("planner_weights", ref.weights_path, ref.weights_sha256, 0))
    if hashlib.sha256(data).hexdigest() != ref.weights_sha256:
        raise ClapError(f"planner weights {ref.weights_path} do not match their sha256 {ref.weights_sha256[:12]}")
    model = ReferencePlanner(ref.config)
    model.load_state_dict(st_load(data))
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    if model.weights_hash() != ref.backbone_hash:
        raise ClapError(f"planner {ref.weights_path} loads with hash {model.weights_hash()}, not {ref.backbone_hash}")
    return model


def latest_planner(catalog: Catalog, backbone_hash: str | None = None) -> PlannerRef:
    """The newest planner in the catalog, or the one with ``backbone_hash`` (a prefix is enough)."""
    if catalog.version("planners") is None:
        raise ClapError(f"no planner in the catalog at {catalog.root}; run `clap planner train` first")
    rows = catalog.read_table("planners").to_pylist()
    if backbone_hash:
        rows = [r for r in rows if r["backbone_hash"].startswith(backbone_hash)]
        if not rows:
            raise ClapError(f"no planner with hash {backbone_hash!r} in the catalog at {catalog.root}")
    r = rows[-1]
    return PlannerRef(r["backbone_hash"], r["weights_path"], r["weights_sha256"], r["config_json"])
