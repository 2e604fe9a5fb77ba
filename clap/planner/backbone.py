"""The Backbone protocol: what CLAP needs from a frozen planner.

Sequence layout at the transformer input (docs/method.md, readout section):

    [prefix: system + visual rows] [prompt slot: P_A, P_B, ...] [suffix: command, ego status,
                                                                 history, hint tokens, trajectory queries]

The prefix never depends on the prompts (causal attention), so it is embedded
once per frame. The readout h is the mean over the suffix rows (every row after
the prompts) of the output of decoder block ``layer`` (Hugging Face
``hidden_states[layer + 1]``), in fp32.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import torch


@dataclass(frozen=True)
class Embedded:
    """One batch embedded up to the prompt slot, plus its suffix rows."""

    prefix: torch.Tensor  # (B, P, d) system + visual rows
    suffix: torch.Tensor  # (B, S, d) command, ego status, history, hints, queries
    n_queries: int  # the last n_queries suffix rows are the trajectory queries
    base: torch.Tensor  # (B, 8, 3) trajectory prior the head's output is added to


@dataclass(frozen=True)
class BackboneOutput:
    trajectory: torch.Tensor | None  # (B, 8, 3) x, y, heading in the current ego frame; None with readout_only
    readout: torch.Tensor  # (B, d) mean over the suffix rows at the chosen layer, fp32
    visual: torch.Tensor  # (B, d) mean over the visual rows at the chosen layer (probes, ablations)
    # (B, d) mean over the rows of the first prompt in the sequence at the chosen layer: those rows attend to the
    # visual rows, so unlike the prefix they are frame-dependent; None when no prompt is in the sequence
    prompt_readout: torch.Tensor | None = None


class Backbone(Protocol):
    d_model: int
    n_layers: int

    def weights_hash(self) -> str:
        """A stable hash of the frozen weights; asserted unchanged around every run."""
        ...

    def embed(self, batch: dict[str, torch.Tensor]) -> Embedded:
        ...

    def cache_prefix(self, emb: Embedded) -> Any:
        """Per-layer keys/values of the prefix rows, computed once per frame (they never see a prompt)."""
        ...

    def run(self, emb: Embedded, prompts: list[torch.Tensor] | None = None, layer: int | None = None,
            masked_prompts: tuple[int, ...] = (), dropped_prompts: tuple[int, ...] = (),
            cache: Any = None, readout_only: bool = False) -> BackboneOutput:
        """Forward with ``prompts`` (each (B or 1, r, d)) spliced in order between prefix and suffix. A backbone may
        also take deep prompts, (B or 1, n_layers, r, d): rows of their own at the input of every block (the
        reference planner does; one that does not refuses them with a ValueError).

        ``readout_only`` lets a backbone stop after block ``layer`` (no trajectory): stage 1 needs nothing more.

        ``masked_prompts`` names prompts (by index) whose attention columns are
        masked for every query while all position ids stay those of the full
        sequence: the same as dropping them with unchanged positions
        (``dropped_prompts``). With ``cache`` from ``cache_prefix`` only the rows
        after the prefix are computed.
        """
        ...

    def camera_means(self, emb: Embedded, front_columns: int = 0) -> torch.Tensor:
        """(B, G, d) fp32: the mean input row (before block 0) of each camera's visual rows, cameras in the prefix's
        order (CAM_F0 first in this project's batches); with ``front_columns`` > 0, then the first camera's rows
        pooled in that many groups of image columns, left to right. A prompt mixture reads them (which camera, and
        which side of the road ahead, a change comes from)."""
        ...

    def notice(self, batch: dict[str, torch.Tensor], words: list[str]) -> dict[str, torch.Tensor]:
        """The batch with an explicit notice (scene words as hint tokens) inserted in the suffix."""
        ...
