"""One factory for every registered backbone kind: a ``planners`` row (a PlannerRef) in, the frozen backbone out.

Every load checks the rebuilt backbone's weights hash against the row's, so a prompt file, the backbone hash it was
trained against and the weights it is applied to always match; a VLM folder that moved or changed is refused with a
one-line error naming the folder and both hashes.
"""

from __future__ import annotations

from collections.abc import Callable

from clap.catalog import Catalog
from clap.errors import ClapError
from clap.planner.artifacts import PlannerRef, stored_weights
from clap.planner.backbone import Backbone, Capability
from clap.planner.reference import PlannerConfig, ReferencePlanner

VLM_KINDS = ("qwen2_5_vl", "qwen3_vl")
KINDS = ("reference", *VLM_KINDS)


def reference_config(config: dict) -> PlannerConfig:
    return PlannerConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in config.items()})


def _load_reference(catalog: Catalog, ref: PlannerRef) -> ReferencePlanner:
    model = ReferencePlanner(reference_config(ref.config))
    model.load_state_dict(stored_weights(catalog, ref))
    return model


def _load_vlm(catalog: Catalog, ref: PlannerRef) -> Backbone:
    from clap.planner.qwen_planner import load_qwen_planner  # transformers only when a VLM is asked for

    return load_qwen_planner(ref, stored_weights(catalog, ref))


_LOADERS: dict[str, Callable[[Catalog, PlannerRef], Backbone]] = {
    "reference": _load_reference, **{kind: _load_vlm for kind in VLM_KINDS}}


def capabilities(kind: str) -> frozenset[Capability]:
    """What a backbone of ``kind`` can do, without loading one."""
    if check_kind(kind) == "reference":
        return ReferencePlanner.capabilities
    from clap.planner.qwen_vl import QwenVLBackbone

    return QwenVLBackbone.capabilities


def check_kind(kind: str) -> str:
    if kind not in _LOADERS:
        raise ClapError(f"unknown backbone {kind!r}; expected one of {', '.join(KINDS)}")
    return kind


def load_backbone(catalog: Catalog, ref: PlannerRef) -> Backbone:
    """The frozen backbone ``ref`` describes, every weight with requires_grad off, its hash checked."""
    model = _LOADERS[check_kind(ref.kind)](catalog, ref)
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    got = model.weights_hash()
    if got != ref.backbone_hash:
        where = f" from {ref.model_dir}" if ref.model_dir else f" from {ref.weights_path}"
        raise ClapError(f"the {ref.kind} backbone{where} loads with hash {got}, not the {ref.backbone_hash} its "
                        "planners row records: other weights than the ones its prompts were trained against")
    return model
