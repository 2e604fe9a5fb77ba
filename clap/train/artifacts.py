"""Prompt pairs as catalog artefacts: safetensors bytes at a content address plus a `prompts` row."""

from __future__ import annotations

import dataclasses
import json

import pyarrow as pa
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from clap.catalog import Catalog, FileRef, Lineage
from clap.hashing import stable_hash
from clap.train.methods import PromptPair
from clap.train.settings import ClapSettings

_NAMES = ("P_A", "P_B")


def prompt_bytes(pair: PromptPair) -> bytes:
    tensors = {(_NAMES[i] if len(pair.prompts) == 2 else "P"): p.contiguous() for i, p in enumerate(pair.prompts)}
    if pair.d_star is not None:
        tensors["d_star"] = pair.d_star.contiguous()
    return st_save(tensors, metadata={"method": pair.method})


def save_prompts(catalog: Catalog, roadblock_id: str, pair: PromptPair, settings: ClapSettings, backbone_hash: str,
                 partition_version: int, lineage: Lineage) -> FileRef:
    ref = catalog.put_file("prompt_weights", prompt_bytes(pair), "safetensors")
    row = {
        "roadblock_id": [roadblock_id], "method": [pair.method], "seed": [settings.seed], "m": [settings.m],
        "n": [settings.n], "layer": [settings.layer], "readout": ["suffix"], "backbone_hash": [backbone_hash],
        "partition_version": [partition_version], "settings_hash": [stable_hash(dataclasses.asdict(settings))],
        "train_losses_json": [json.dumps(pair.losses)], "train_seconds": [pair.seconds], "path": [ref.path],
    }
    catalog.write_table("prompts", pa.table(row), lineage, mode="append")
    return ref


def load_prompts(catalog: Catalog, ref: FileRef, method: str) -> PromptPair:
    tensors = st_load(catalog.read_file(ref))
    prompts = (tensors["P"],) if "P" in tensors else (tensors["P_A"], tensors["P_B"])
    return PromptPair(method, prompts, tensors.get("d_star"))
