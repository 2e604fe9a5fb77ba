"""The Backbone protocol: what CLAP needs from a frozen planner, and what only some backbones can do.

Sequence layout at the transformer input (research/journal.md, readout section):

    [prefix: system + visual rows] [prompt slot: P_A, P_B, ...] [suffix: command, ego status,
                                                                 history, hint tokens, trajectory queries]

The prefix never depends on the prompts (causal attention), so it is embedded
once per frame. The readout h is the mean over the suffix rows (every row after
the prompts) of the output of decoder block ``layer`` (Hugging Face
``hidden_states[layer + 1]``), in fp32.

Everything above the planner layer (training, evaluation, the gate, the prompt
mixture) is typed against ``Backbone``. What a backbone may lack is a declared
``Capability``; a method that needs one names it, and ``require`` refuses the
run before any training starts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import torch

from clap.planner.capability import Capability, CapabilityError, require  # noqa: F401  (re-exported)

if TYPE_CHECKING:  # a type only: the data module imports the catalog, which the protocol does not need
    from clap.planner.data import CameraSizes, PlannerData


@dataclass(frozen=True)
class Embedded:
    """One batch embedded up to the prompt slot, plus its suffix rows."""

    prefix: torch.Tensor  # (B, P, d) system + visual rows
    suffix: torch.Tensor  # (B, S, d) command, ego status, history, hints, queries
    n_queries: int  # the last n_queries suffix rows are the trajectory queries
    base: torch.Tensor  # (B, 8, 3) trajectory prior the head's output is added to

    def select(self, idx: torch.Tensor) -> "Embedded":
        """The frames ``idx`` of the batch (a backbone's own subclass keeps what else it carries per frame)."""
        return Embedded(self.prefix[idx], self.suffix[idx], self.n_queries, self.base[idx])


@dataclass(frozen=True)
class BackboneOutput:
    trajectory: torch.Tensor | None  # (B, 8, 3) x, y, heading in the current ego frame; None with readout_only
    readout: torch.Tensor  # (B, d) mean over the suffix rows at the chosen layer, fp32
    visual: torch.Tensor  # (B, d) mean over the visual rows at the chosen layer (probes, ablations)
    # (B, d) mean over the rows of the first prompt in the sequence at the chosen layer: those rows attend to the
    # visual rows, so unlike the prefix they are frame-dependent; None unless run was asked for it, when no prompt is
    # in the sequence, or when the backbone lacks Capability.PROMPT_ROW_READOUT
    prompt_readout: torch.Tensor | None = None


class AttentionUpdate(Protocol):
    """What a backbone with ``Capability.WEIGHT_ADAPTER`` reads from an adapter (clap/prompting/adapter.py)."""

    n_blocks: int

    def deltas(self, block: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Block ``block``'s additive updates of its attention input (q, k, v) and output projection weights."""
        ...


class Backbone(Protocol):
    kind: str  # the registered kind that rebuilds it (clap.planner.loading)
    d_model: int
    n_layers: int
    capabilities: frozenset[Capability]
    cameras: "CameraSizes"  # the image sizes its inputs are decoded at

    def weights_hash(self) -> str:
        """A stable hash of the frozen weights; asserted unchanged around every run."""
        ...

    def inputs(self, data: "PlannerData", idx, notice: list[list[str]] | None = None) -> dict[str, torch.Tensor]:
        """The model's own input batch for frames ``idx`` of ``data``; with ``notice``, each frame's hint words
        inserted as an explicit notice (the same words for every frame of one call where the backbone needs it)."""
        ...

    def embed(self, batch: dict[str, torch.Tensor]) -> Embedded:
        ...

    def cache_prefix(self, emb: Embedded) -> Any:
        """Per-layer keys/values of the prefix rows, computed once per frame (they never see a prompt). The result
        has ``select(idx)``, ``visual`` (per block, (B, d) mean over the visual rows) and ``length``. A backbone with
        ``Capability.WEIGHT_ADAPTER`` also takes ``adapter=``: the prefix under that update (run gets the same)."""
        ...

    def run(self, emb: Embedded, prompts: list[torch.Tensor] | None = None, layer: int | None = None,
            masked_prompts: tuple[int, ...] = (), dropped_prompts: tuple[int, ...] = (),
            cache: Any = None, readout_only: bool = False, prompt_readout: bool = False) -> BackboneOutput:
        """Forward with ``prompts`` (each (B or 1, r, d)) spliced in order between prefix and suffix. With
        ``Capability.DEEP_PROMPTS`` a prompt may also be (B or 1, n_layers, r, d): rows of its own at the input of
        every block; a backbone without it refuses them with a ValueError.

        ``readout_only`` lets a backbone with ``Capability.EARLY_EXIT`` stop after block ``layer`` (no
        trajectory): stage 1 needs nothing more. Others run on and return the trajectory anyway.

        ``masked_prompts`` names prompts (by index) whose attention columns are
        masked for every query while all position ids stay those of the full
        sequence: the same as dropping them with unchanged positions
        (``dropped_prompts``). With ``cache`` from ``cache_prefix`` only the rows
        after the prefix are computed. ``prompt_readout`` asks for ``BackboneOutput.prompt_readout`` too
        (``Capability.PROMPT_ROW_READOUT``): a backbone may skip the prompt rows' outputs at the last block it runs
        when nobody reads them.
        """
        ...

    def camera_means(self, emb: Embedded, front_columns: int = 0) -> torch.Tensor:
        """(B, G, d) fp32: the mean input row (before block 0) of each camera's visual rows, cameras in the prefix's
        order (CAM_F0 first in this project's batches); with ``front_columns`` > 0, then the first camera's rows
        pooled in that many groups of image columns, left to right (``Capability.CAMERA_MEANS``)."""
        ...

    def status_rows(self, emb: Embedded) -> torch.Tensor:
        """(B, R, d) fp32: the input rows (before block 0) that carry the ego's status and its recent history, as the
        backbone embeds them (``Capability.STATUS_ROWS``); R is fixed per backbone."""
        ...

    def notice(self, batch: dict[str, torch.Tensor], words: list[str]) -> dict[str, torch.Tensor]:
        """The batch with an explicit notice (scene words) inserted in the suffix, the same words for every frame."""
        ...
