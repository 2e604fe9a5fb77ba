"""Every knob of CLAP prompt training in one frozen record; the defaults are the paper's recipe."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True, slots=True)
class ClapSettings:
    m: int = 50  # rows of P_A
    n: int = 50  # rows of P_B
    init: Literal["normal", "token_norm"] = "normal"  # N(0, init_scale^2), or rows scaled to the suffix rows' norm
    init_scale: float = 1.0
    stage1_epochs: int = 50
    stage2_epochs: int = 100
    lr: float = 1e-3  # Adam, both stages
    batch_size: int = 32
    tau: float = 0.1  # SupCon temperature (not given in the paper; 0.07-0.1 in reference implementations)
    supcon_lambda: float = 0.0  # weight of challenging positives with another fine label
    # stage 1 adds this weight times the ADE between the planner's trajectory with P_A alone and the frozen
    # planner's, on every training frame: P_A stays in the deployed splice, and 50 rows trained for SupCon alone
    # move the trajectories far (docs/method.md, round 18). Only where a stage 1 runs (not clap_paper_no_stage1)
    stage1_keep: float = 0.0
    k_dirs: int = 3  # d* = top-k right singular vectors
    lambda_dir: float = 0.1
    lambda_reg: float = 0.1
    layer: int = 0  # readout: output of decoder block `layer` (hidden_states[layer + 1])
    normalise_h: bool = False  # L2-normalise h inside L_dir and L_reg (SupCon always normalises)
    extra_loss: Literal["none", "normal_consistency"] = "none"  # keep the frozen output on normal frames
    extra_weight: float = 0.0
    # what SupCon reads in stage 1: the suffix rows after P_B (the paper's splice, docs/method.md), or P_A's own
    # rows, which attend to the visual rows and so can separate frames from block 0 on
    stage1_readout: Literal["suffix", "prompt_rows"] = "suffix"
    # which frames of the roadblock get the prompts: all, or those its gate accepts (clap/train/gate.py)
    apply_rule: Literal["always", "gate"] = "always"
    gate_feature: Literal["stage1", "visual"] = "stage1"  # h(P_A) as stage 1 reads it, or the frozen visual rows
    gate_threshold: float = 0.5  # the gate accepts a frame when p(challenging) exceeds this
    # the gate's L2 penalty on its standardised weights: a roadblock has 40-180 training frames for 64 features, so
    # a weak penalty nearly separates them and the gate is surer of its training frames than of a new traversal's
    gate_l2: float = 1e-2
    # which training frames stage 2's losses average over: all; those the gate accepts (the frames that will get
    # P_B); or the challenging frames the gate accepts and every normal frame. The gate is fitted on these very
    # frames and in-sample accepts almost no normal one (docs/method.md, round 16), while on a new traversal it lets
    # the event-edge normal frames through, so the third keeps stage 2's normal-frame terms at work. Needs the gate
    stage2_frames: Literal["all", "gate_accepted", "gate_accepted_hard"] = "all"
    # with a gate's stage-2 frames: the p(challenging) a training frame needs to enter stage 2 (None: the gate's
    # own threshold); a bar of its own, e.g. lower than deployment's for the frames near the gate's edge
    stage2_threshold: float | None = None
    # which of stage 2's frames L_plan averages over: the challenging ones (the paper), or all of them, so that P_B
    # also learns the trajectories of the normal frames it will be applied to (with a gate: those it accepts)
    plan_frames: Literal["challenging", "all"] = "challenging"
    # P_A in stage 2: frozen (the paper), or trained on with P_B as one prompt of m + n rows that starts as
    # [P_A, fresh P_B rows]; d*, h(P_A) and the gate still come from stage 1's P_A
    stage2_p_a: Literal["frozen", "trained"] = "frozen"
    # L_dir as the paper has it (-projection, unbounded), or a hinge that stops pushing h along d* once the
    # projection (summed over the k directions) reaches this margin; on L2-normalised h it lies within +-2 sqrt(k)
    dir_margin: float | None = None
    # P_B (the soft prompt's rows when it stands alone) as rows of its own at the input of every block instead of
    # the input rows only (prefix tuning); P_A stays an input prompt, since stage 1 reads block `layer`
    deep_prompt: bool = False
    # stage 2's prompt (P_B, or the one trained prompt) conditioned on the frame: its rows plus a per-frame mixture
    # of this many basis prompts, weighted linearly by the frame's standardised features (clap/train/mixture.py);
    # 0 keeps the prompt constant, as the paper has it
    prompt_mixture: int = 0
    # what the mixture's weights read: the frame's visual-row mean at the mixture's block, or h(P_A) as stage 1 reads
    # it (with stage 1's P_A at stage 1's block; for the soft prompt, the P_A its early gate reads)
    # "readout" is the frozen planner's own h at that block (no prompt): unlike the visual rows it has also read the
    # suffix (command, ego status, history), so it knows the speed a timing roadblock turns on; unlike h(P_A) nothing
    # was trained to separate the training frames with it. "visual_readout" concatenates the two
    # "cameras" adds each camera's mean input row to the visual mean, "camera_columns" also the front camera's in
    # four column groups: which camera, and which side of the road ahead, a change comes from
    mixture_feature: Literal["visual", "stage1", "readout", "visual_readout", "cameras", "camera_columns"] = "visual"
    # the block the mixture's visual mean or readout is read at (None: the readout block `layer`); camera means are
    # always the input rows
    mixture_layer: int | None = None
    # L2 penalty on the mixture's (standardised) weights, added to stage 2's objective at every step
    mixture_l2: float = 0.0
    seed: int = 0

    @property
    def mixture_block(self) -> int:
        """The block the prompt mixture's feature is read at."""
        return self.layer if self.mixture_layer is None else self.mixture_layer

    def __post_init__(self) -> None:
        if self.m < 1 or self.n < 0 or self.k_dirs < 1:
            raise ValueError("m >= 1, n >= 0 and k_dirs >= 1 are required")
        if self.tau <= 0 or self.lr <= 0:
            raise ValueError("tau and lr must be positive")
        if not 0 < self.gate_threshold < 1:
            raise ValueError("gate_threshold must lie in (0, 1)")
        if self.stage2_frames != "all" and self.apply_rule != "gate":
            raise ValueError(f"stage2_frames={self.stage2_frames!r} needs apply_rule='gate'")
        if self.stage2_p_a == "trained" and self.deep_prompt:
            raise ValueError("stage2_p_a='trained' needs input prompts (deep_prompt=False)")
        if self.prompt_mixture < 0:
            raise ValueError("prompt_mixture must be >= 0")
        if self.mixture_feature != "visual" and not self.prompt_mixture:
            raise ValueError("mixture_feature needs prompt_mixture > 0")
        if (self.mixture_layer is not None or self.mixture_l2) and not self.prompt_mixture:
            raise ValueError("mixture_layer and mixture_l2 need prompt_mixture > 0")
        if self.mixture_l2 < 0 or (self.mixture_layer is not None and self.mixture_layer < 0):
            raise ValueError("mixture_l2 and mixture_layer must be >= 0")
        if self.mixture_feature == "stage1" and self.mixture_layer not in (None, self.layer):
            raise ValueError("mixture_feature='stage1' reads h(P_A) where stage 1 trained it: mixture_layer must be "
                             "None or equal to layer")
        if self.prompt_mixture and self.deep_prompt:
            raise ValueError("prompt_mixture needs input prompts (deep_prompt=False)")
        if self.stage1_keep < 0:
            raise ValueError("stage1_keep must be >= 0")
        if self.gate_l2 < 0:
            raise ValueError("gate_l2 must be >= 0")
        if self.stage2_threshold is not None:
            if self.stage2_frames == "all":
                raise ValueError("stage2_threshold needs a gate's stage2_frames")
            if not 0 < self.stage2_threshold < 1:
                raise ValueError("stage2_threshold must lie in (0, 1)")
        if self.dir_margin is not None and self.dir_margin <= 0:
            raise ValueError("dir_margin must be positive")
        if self.extra_loss == "none" and self.extra_weight:
            raise ValueError("extra_weight needs an extra_loss")
