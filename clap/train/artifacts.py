"""Prompt sets as catalog artefacts: safetensors bytes at a content address (their `prompts` rows are
written by the run's commit, clap.evaluate.commit)."""

from __future__ import annotations

import json
import struct

from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from clap.catalog import Catalog, FileRef
from clap.train.gate import Gate
from clap.train.methods import PromptPair
from clap.train.mixture import PromptMixture

_NAMES = ("P_A", "P_B")


def prompt_bytes(pair: PromptPair) -> bytes:
    tensors = {(_NAMES[i] if len(pair.prompts) == 2 else "P"): p.contiguous() for i, p in enumerate(pair.prompts)}
    if pair.d_star is not None:
        tensors["d_star"] = pair.d_star.contiguous()
    if pair.stage1_p_a is not None:
        tensors["stage1_P_A"] = pair.stage1_p_a.clone().contiguous()  # a gate may hold the same tensor
    metadata = {"method": pair.method}
    if pair.gate is not None:
        tensors.update({k: v.contiguous() for k, v in pair.gate.tensors().items()})
        metadata["gate_feature"] = pair.gate.feature
    if pair.mixture is not None:
        tensors.update({k: v.contiguous() for k, v in pair.mixture.tensors().items()})
        metadata["mixture_feature"] = pair.mixture.feature
    return st_save(tensors, metadata=metadata)


def store_prompts(catalog: Catalog, pair: PromptPair) -> FileRef:
    return catalog.put_file("prompt_weights", prompt_bytes(pair), "safetensors")


def load_prompts(catalog: Catalog, ref: FileRef, method: str) -> PromptPair:
    data = catalog.read_file(ref)
    tensors = st_load(data)
    prompts = (tensors["P"],) if "P" in tensors else (tensors["P_A"], tensors["P_B"])
    gate = None
    if "gate_weight" in tensors:
        gate = Gate.from_tensors(_metadata(data)["gate_feature"], tensors)
    mixture = None
    if "mixture_weight" in tensors:
        mixture = PromptMixture.from_tensors(_metadata(data)["mixture_feature"], tensors)
    return PromptPair(method, prompts, tensors.get("d_star"), gate=gate, mixture=mixture,
                      stage1_p_a=tensors.get("stage1_P_A"))


def _metadata(data: bytes) -> dict[str, str]:
    # safetensors' header: 8 little-endian bytes of length, then JSON with "__metadata__"
    (n,) = struct.unpack("<Q", data[:8])
    return json.loads(data[8:8 + n]).get("__metadata__", {})
