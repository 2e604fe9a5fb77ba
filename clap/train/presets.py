"""The methods the evaluation compares: each a training recipe, the settings it changes, and its scope.

A run's ClapSettings carry the budget (prompt rows, epochs) that every method shares; a method changes only how it
trains and applies its prompts (learning rate, batch size, per-frame rule, ...), never the budget, so that methods
compared in one run had the same rows and epochs. `clap` is the project's method (docs/method.md says what it
changes from the paper and the validation evidence for each change); `clap_paper` is the paper's recipe read
literally. Every rule or loss `clap` adds is offered to the soft prompt too (`soft_prompt_mixture`: the frame-
conditioned prompt and the optimiser; `soft_prompt_gated`: the per-frame gate of rounds 1-20, which `clap_gated`
keeps for CLAP), so that a win is attributed to what earned it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from types import MappingProxyType

from clap.train.settings import ClapSettings

BUDGET_FIELDS = ("m", "n", "stage1_epochs", "stage2_epochs", "seed")

# What `clap` changes from the paper's recipe (docs/method.md, research rounds 2-22 on the validation split)
CLAP_CHANGES = MappingProxyType({
    "lr": 1e-2,  # the paper's 1e-3 moves no prompt on this planner within the budget
    "batch_size": 8,  # a roadblock has 40-180 training frames: 32 gives 2-6 steps an epoch
    "normalise_h": True,  # L_dir and L_reg on the unit sphere, as SupCon reads h; raw h lets -L_dir grow unbounded
    # rows drawn from N(0, 0.1^2): the blocks layer-normalise them, so the same Adam step turns a short row ten
    # times further than a N(0, 1) row
    "init_scale": 0.1,
    "dir_margin": 0.1,  # L_dir stops pulling h along d* once it has moved 0.1 there, leaving P_B to L_plan
    # stage 2 trains P_A on with P_B (one prompt that starts as [P_A, fresh P_B]): with P_A frozen, stage 2 moves half
    # the rows the soft prompt moves, and prompts on this planner are limited by reach (rounds 11, 12, 20)
    "stage2_p_a": "trained",
    # the prompt conditioned on the frame: its rows plus a per-frame mixture of 4 basis prompts weighted by the
    # frame's own inputs (clap/train/mixture.py; what they read is the next entry). A constant prompt cannot both
    # brake for one scene and leave another alone; this one can, so it goes on every frame, without the gate
    # (round 21)
    "prompt_mixture": 4,
    # the weights read the visual mean and each camera's mean input row, the front camera's also in four column
    # groups: which camera and which side of the road a change is on (round 22: 0.77x -> 0.75x on hard frames)
    "mixture_feature": "camera_columns",
    # and L_plan on every training frame, normal ones too, so the mixture learns to leave normal frames alone
    "plan_frames": "all",
})
# clap's frame-conditioned prompt and optimiser for the unconstrained soft prompt: only stage 1, d*, L_dir and L_reg
# differ
SOFT_MIXTURE_CHANGES = MappingProxyType({k: CLAP_CHANGES[k] for k in ("lr", "batch_size", "init_scale",
                                                                       "prompt_mixture", "mixture_feature",
                                                                       "plan_frames")})
# The per-frame gate of rounds 1-20: the prompts only where stage 1's view of the frame says "challenging", with
# p > 0.9, and stage 2 on the training frames the gate accepts (clap/train/gate.py)
GATE_CHANGES = MappingProxyType({"apply_rule": "gate", "gate_threshold": 0.9, "stage2_frames": "gate_accepted"})
# The soft prompt with round 20's optimiser and the gate (a constant prompt, as round 20's `clap` had)
SOFT_GATED_CHANGES = MappingProxyType({"lr": 1e-2, "batch_size": 8, "init_scale": 0.1, **GATE_CHANGES})
# `clap` behind the gate, with stage 2 on the gate's frames and L_plan on their hard ones (round 21's gated mixture)
CLAP_GATED_CHANGES = MappingProxyType({**{k: v for k, v in CLAP_CHANGES.items() if k != "plan_frames"},
                                       **GATE_CHANGES})


@dataclass(frozen=True)
class MethodSpec:
    recipe: str | None  # the training method (clap.train.methods.METHODS); None: nothing is trained
    changes: tuple[tuple[str, object], ...] = ()  # (ClapSettings field, value) pairs
    merged: bool = False  # one prompt set trained on every roadblock at once and applied everywhere

    def __post_init__(self) -> None:
        budget = sorted({name for name, _ in self.changes} & set(BUDGET_FIELDS))
        if budget:
            raise ValueError(f"a method may not change the run's budget {budget}")

    def settings(self, base: ClapSettings) -> ClapSettings:
        return dataclasses.replace(base, **dict(self.changes))


METHOD_SPECS: MappingProxyType[str, MethodSpec] = MappingProxyType({
    "frozen": MethodSpec(None),
    "notice": MethodSpec(None),
    "soft_prompt": MethodSpec("soft_prompt"),
    "soft_prompt_gated": MethodSpec("soft_prompt", tuple(SOFT_GATED_CHANGES.items())),
    "soft_prompt_mixture": MethodSpec("soft_prompt", tuple(SOFT_MIXTURE_CHANGES.items())),
    "merged": MethodSpec("clap_paper", merged=True),
    "clap_paper": MethodSpec("clap_paper"),
    "clap_paper_no_stage1": MethodSpec("clap_paper_no_stage1"),
    "clap_paper_random_dir": MethodSpec("clap_paper_random_dir"),
    "clap_merged": MethodSpec("clap_paper", tuple(CLAP_CHANGES.items()), merged=True),
    "clap": MethodSpec("clap_paper", tuple(CLAP_CHANGES.items())),
    "clap_no_stage1": MethodSpec("clap_paper_no_stage1", tuple(CLAP_CHANGES.items())),
    "clap_random_dir": MethodSpec("clap_paper_random_dir", tuple(CLAP_CHANGES.items())),
    "clap_gated": MethodSpec("clap_paper", tuple(CLAP_GATED_CHANGES.items())),
})

# What `clap demo` and `clap prompts train` run unless told otherwise: the project's method, its ablations, the
# soft prompt with and without clap's frame-conditioned prompt, the merged scope and the paper's recipe for reference.
# benchmarks/clap_table.py runs every method: the gated ones and the paper's ablations too.
DEFAULT_METHODS = ("frozen", "notice", "soft_prompt", "soft_prompt_mixture", "clap_paper", "clap_merged", "clap",
                   "clap_no_stage1", "clap_random_dir")
