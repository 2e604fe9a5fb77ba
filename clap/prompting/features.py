"""Per-frame features a gate or a prompt mixture reads, from the frame's own inputs through the frozen backbone.

At deployment a vehicle has no labels, so every feature here reads only the frame (and, for a stage-1 view, the
roadblock's stored P_A). A feature is named in the prompt file; ``read_feature`` finds its reader in a registry,
so a stored gate or mixture is read at evaluation exactly as it was at training. The shipped methods use these:

- ``camera_columns``: the mean of the visual rows at block ``layer``, then each camera's mean input row, then the
  front camera's rows pooled in four column groups (``Backbone.camera_means``): which camera, and which side of the
  road ahead, a change comes from;
- ``camera_status``: ``camera_columns`` followed by the backbone's embedded ego-status and history rows
  (``Backbone.status_rows``): how fast the ego goes and has gone, which a timing scenario (stop sign, crosswalk,
  slow bus) turns on. The shipped mixture reads it since issue 28 (research/journal.md, issue 28 rounds 2-3);
  prompt files that name ``camera_columns`` read as they were trained;
- ``stage1_suffix``: h(P_A) as stage 1 reads it (P_B's rows reserved, left out with every position kept).

Research registers the others it tried with ``register_feature``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from clap.errors import ClapError
from clap.planner.backbone import Backbone, Embedded

FRONT_COLUMNS = 4  # column groups of the front camera in ``camera_columns``

# (model, emb, cache, layer, prompt, n_reserved) -> (B, d_f); prompt and n_reserved only for a stage-1 view
Reader = Callable[[Backbone, Embedded, Any, int, "torch.Tensor | None", int], torch.Tensor]


@torch.no_grad()
def stage1_view(model: Backbone, emb: Embedded, p_a: torch.Tensor, n_reserved: int, layer: int,
                cache: Any = None) -> torch.Tensor:
    """(B, d) h(P_A) as stage 1 reads it: P_B's ``n_reserved`` rows left out with every position kept, read from
    the suffix rows. Training, the gate and the report share it."""
    slot = torch.zeros(1, n_reserved, p_a.shape[-1], device=p_a.device, dtype=p_a.dtype)
    return model.run(emb, [p_a, slot], layer=layer, dropped_prompts=(1,), cache=cache, readout_only=True).readout


def _camera_columns(model: Backbone, emb: Embedded, cache: Any, layer: int, prompt, n_reserved: int) -> torch.Tensor:
    cache = cache if cache is not None else model.cache_prefix(emb)
    return torch.cat([cache.visual[layer], model.camera_means(emb, FRONT_COLUMNS).flatten(1)], dim=1)


def _camera_status(model: Backbone, emb: Embedded, cache: Any, layer: int, prompt, n_reserved: int) -> torch.Tensor:
    return torch.cat([_camera_columns(model, emb, cache, layer, prompt, n_reserved),
                      model.status_rows(emb).flatten(1)], dim=1)


def _stage1_suffix(model: Backbone, emb: Embedded, cache: Any, layer: int, prompt, n_reserved: int) -> torch.Tensor:
    if prompt is None:
        raise ClapError("the stage1_suffix feature reads h(P_A): it needs the stored P_A")
    return stage1_view(model, emb, prompt, n_reserved, layer, cache)


_READERS: dict[str, Reader] = {"camera_columns": _camera_columns, "camera_status": _camera_status,
                               "stage1_suffix": _stage1_suffix}


def register_feature(name: str, reader: Reader) -> None:
    """Make ``name`` readable by ``read_feature`` (research features; the shipped ones are registered here)."""
    if name in _READERS and _READERS[name] is not reader:
        raise ValueError(f"a different reader is already registered as feature {name!r}")
    _READERS[name] = reader


@torch.no_grad()
def read_feature(model: Backbone, emb: Embedded, cache: Any, feature: str, layer: int,
                 prompt: torch.Tensor | None = None, n_reserved: int = 0) -> torch.Tensor:
    """(B, d_f) the named feature of the frames embedded as ``emb`` (``cache``: their prefix cache, or None)."""
    try:
        reader = _READERS[feature]
    except KeyError:
        raise ClapError(f"unknown frame feature {feature!r} (registered: {', '.join(sorted(_READERS))}); a prompt "
                        "file written by research code needs that code's features registered") from None
    return reader(model, emb, cache, layer, prompt, n_reserved)
