"""A roadblock's trained prompts as one record, and as a catalog artefact: safetensors bytes at a content address
(their ``prompts`` table rows are written by the run's commit, clap.jobs.commit_runs).

The file holds what a vehicle needs to apply them: the prompts in splice order, d*, the gate and the mixture when
the method has them, and stage 1's own P_A when stage 2 trained it on; for the low-rank adapter method, the adapter
in place of prompts.
"""

from __future__ import annotations

import dataclasses
import json
import struct
from dataclasses import dataclass, field

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from clap.catalog import Catalog, FileRef
from clap.hashing import canonical_safetensors
from clap.prompting.adapter import LowRankAdapter
from clap.prompting.gate import Gate
from clap.prompting.mixture import PromptMixture

_NAMES = ("P_A", "P_B")


@dataclass(frozen=True)
class PromptSet:
    method: str
    # spliced in order: (P_A, P_B), or (P,) for the soft prompt and for CLAP with P_A trained on in stage 2 (its
    # first m rows began as stage 1's P_A, which the gate keeps)
    prompts: tuple[torch.Tensor, ...]
    d_star: torch.Tensor | None  # (k, d)
    losses: dict[str, list[float]] = field(default_factory=dict)
    seconds: float = 0.0
    gate: Gate | None = None  # the per-frame application rule, when the method has one
    mixture: PromptMixture | None = None  # conditions the last prompt on the frame, when the method has one
    # stage 1's P_A (1, m, d) when stage 2 trained P_A on, so the prompts no longer hold it: h(P_A) as stage 1 saw it
    # stays inspectable (the report's embedding figure) whether or not a gate or mixture also keeps a copy
    stage1_p_a: torch.Tensor | None = None
    adapter: LowRankAdapter | None = None  # the low-rank adapter method's update, with no prompts

    def __post_init__(self) -> None:
        if self.adapter is not None:
            if self.prompts or self.mixture is not None:
                raise ValueError("a prompt set with an adapter holds no prompts and no mixture")
        elif len(self.prompts) not in (1, 2):
            raise ValueError(f"a prompt set holds one prompt or a pair (P_A, P_B), got {len(self.prompts)}")

    def to(self, device: torch.device | str) -> "PromptSet":
        """The set with every tensor on ``device``: a file loads on the CPU, a backbone may read frames elsewhere."""
        def move(t):
            return None if t is None else t.to(device)

        return dataclasses.replace(self, prompts=tuple(p.to(device) for p in self.prompts), d_star=move(self.d_star),
                                   gate=None if self.gate is None else self.gate.to(device),
                                   mixture=None if self.mixture is None else self.mixture.to(device),
                                   stage1_p_a=move(self.stage1_p_a),
                                   adapter=None if self.adapter is None else self.adapter.to(device))


def prompt_bytes(pset: PromptSet) -> bytes:
    tensors = {(_NAMES[i] if len(pset.prompts) == 2 else "P"): p for i, p in enumerate(pset.prompts)}
    if pset.d_star is not None:
        tensors["d_star"] = pset.d_star
    if pset.stage1_p_a is not None:
        tensors["stage1_P_A"] = pset.stage1_p_a.clone()  # a gate may hold the same tensor
    metadata = {"method": pset.method}
    if pset.gate is not None:
        tensors.update(pset.gate.tensors())
        metadata["gate_feature"] = pset.gate.feature
    if pset.mixture is not None:
        tensors.update(pset.mixture.tensors())
        metadata["mixture_feature"] = pset.mixture.feature
    if pset.adapter is not None:
        tensors.update(pset.adapter.tensors())
        metadata["adapter_scale"] = repr(pset.adapter.scale)
    # the file is the same whatever device trained the prompts
    return canonical_safetensors(st_save({k: v.detach().cpu().contiguous() for k, v in tensors.items()},
                                         metadata=metadata))


def store_prompts(catalog: Catalog, pset: PromptSet) -> FileRef:
    return catalog.put_file("prompt_weights", prompt_bytes(pset), "safetensors")


def load_prompts(catalog: Catalog, ref: FileRef, method: str) -> PromptSet:
    return prompts_from_bytes(catalog.read_file(ref), method)


def prompts_from_bytes(data: bytes, method: str) -> PromptSet:
    """The prompt set a file's bytes hold (``prompt_bytes`` made them): what a vehicle applies."""
    tensors = st_load(data)
    adapter = None
    if "adapter_scale" in _metadata(data):
        adapter = LowRankAdapter.from_tensors(tensors, float(_metadata(data)["adapter_scale"]))
    prompts = (tensors["P"],) if "P" in tensors else (tensors["P_A"], tensors["P_B"]) if "P_A" in tensors else ()
    gate = None
    if "gate_weight" in tensors:
        gate = Gate.from_tensors(_metadata(data)["gate_feature"], tensors)
    mixture = None
    if "mixture_weight" in tensors:
        mixture = PromptMixture.from_tensors(_metadata(data)["mixture_feature"], tensors)
    return PromptSet(method, prompts, tensors.get("d_star"), gate=gate, mixture=mixture,
                     stage1_p_a=tensors.get("stage1_P_A"), adapter=adapter)


def _metadata(data: bytes) -> dict[str, str]:
    # safetensors' header: 8 little-endian bytes of length, then JSON with "__metadata__"
    (n,) = struct.unpack("<Q", data[:8])
    return json.loads(data[8:8 + n]).get("__metadata__", {})
