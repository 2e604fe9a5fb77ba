"""What only some backbones can do, and the check that refuses a method before training: apart from the backbone
Protocol so that the method registry (and the command line that lists it) loads without torch."""

from __future__ import annotations

from enum import Enum

from clap.errors import ClapError


class Capability(str, Enum):
    """What only some backbones can do."""

    # cache_prefix: the prefix rows' keys and values once per frame, reused by every step (stage 1, stage 2, the
    # gate and the mixture's features); the training code needs it
    PREFIX_CACHE = "prefix_cache"
    # cache_prefix on a prefix extended by prompt rows keeps their positions, so stage 2 caches the frozen P_A with
    # the prefix (true where position ids are row indices; not with Qwen-VL's M-RoPE, which reads token ids)
    PREFIX_EXTENSION = "prefix_extension"
    # BackboneOutput.prompt_readout: the mean of the first prompt's own rows at the readout block
    PROMPT_ROW_READOUT = "prompt_row_readout"
    # prompts of shape (B, n_layers, r, d): rows of their own at the input of every block (prefix tuning)
    DEEP_PROMPTS = "deep_prompts"
    # run(readout_only=True) stops after the readout block instead of running every block
    EARLY_EXIT = "early_exit"
    # camera_means: each camera's mean input row, and the front camera's column groups
    CAMERA_MEANS = "camera_means"
    # status_rows: the input rows that carry the ego's status and history, as the backbone embeds them
    STATUS_ROWS = "status_rows"
    # cache_prefix and run take ``adapter``: a low-rank update of every block's attention projections, applied on the
    # fly with the frozen weights left as they are (clap/prompting/adapter.py)
    WEIGHT_ADAPTER = "weight_adapter"


class CapabilityError(ClapError, ValueError):
    """A method asked for something the backbone cannot do; raised before any training."""


def require(method: str, needs: frozenset[Capability] | set[Capability], kind: str,
            capabilities: frozenset[Capability], backbone_hash: str = "") -> None:
    """Refuse ``method`` on a backbone of ``kind`` with ``capabilities`` when it lacks one the method needs, naming the
    method, the backbone and the capability."""
    missing = sorted(c.value for c in needs if c not in capabilities)
    if missing:
        name = f"{kind} backbone {backbone_hash}".strip()
        raise CapabilityError(f"method {method!r} needs the backbone capability {', '.join(missing)}, which the "
                              f"{name} does not have")
