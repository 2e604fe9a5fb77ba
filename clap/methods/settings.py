"""The settings of CLAP prompt training: one frozen record, the defaults the paper's recipe; the per-frame gate and
the frame-conditioned prompt are optional nested records.

Only what a shipped method sets lives here (clap/methods/registry.py); the knobs the method research tried and
did not keep live in research/ beside the rounds that tried them (research/journal.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from clap.conditions import CONDITIONS
from clap.errors import ClapError


class SettingsError(ClapError, ValueError):
    """Settings that cannot be trained with: one line naming the field and what it must be."""


@dataclass(frozen=True, slots=True)
class GateSettings:
    """A per-frame rule: a roadblock's prompts go only to frames whose stage-1 view h(P_A) a class-balanced logistic
    regression scores challenging (clap/prompting/gate.py). It is fitted on the training frames before stage 2, and
    stage 2's terms average over the training frames it accepts (the frames that will get the prompts)."""

    threshold: float = 0.5  # accept a frame when p(challenging) exceeds this
    # L2 penalty on the standardised weights: a roadblock has 40-180 training frames for 64 features, so a weak
    # penalty nearly separates them and the gate is surer of its training frames than of a new traversal's
    l2: float = 1e-2

    def __post_init__(self) -> None:
        if not 0 < self.threshold < 1:
            raise SettingsError(f"gate.threshold must lie in (0, 1), got {self.threshold}")
        if self.l2 < 0:
            raise SettingsError(f"gate.l2 must be >= 0, got {self.l2}")


MIXTURE_FEATURES = ("camera_status", "camera_columns")  # what a shipped mixture may read


@dataclass(frozen=True, slots=True)
class MixtureSettings:
    """Stage 2's prompt conditioned on the frame: its rows plus a mixture of ``k`` basis prompts weighted linearly by
    the frame's standardised inputs (clap/prompting/mixture.py). ``feature`` names them (clap/prompting/features.py):
    ``camera_columns`` is the visual rows' mean at the readout block, each camera's mean input row and the front
    camera's in four column groups; ``camera_status`` (the default since issue 28) adds the ego's embedded status
    and history rows."""

    k: int = 4
    feature: str = "camera_status"

    def __post_init__(self) -> None:
        if self.k < 1:
            raise SettingsError(f"mixture.k must be >= 1, got {self.k}")
        if self.feature not in MIXTURE_FEATURES:
            raise SettingsError(f"mixture.feature must be one of {', '.join(MIXTURE_FEATURES)}, got {self.feature!r}")


@dataclass(frozen=True, slots=True)
class AdapterSettings:
    """A low-rank adapter in place of prompts (clap/prompting/adapter.py): every block's attention projections get
    an update of this rank, trained on L_plan for the run's stage 1 + stage 2 epochs (the soft prompt's budget)."""

    rank: int = 4
    scale: float = 1.0  # the update is scale * U D

    def __post_init__(self) -> None:
        if self.rank < 1:
            raise SettingsError(f"adapter.rank must be >= 1, got {self.rank}")
        if self.scale <= 0:
            raise SettingsError(f"adapter.scale must be positive, got {self.scale}")


@dataclass(frozen=True, slots=True)
class ClapSettings:
    m: int = 50  # rows of P_A
    n: int = 50  # rows of P_B
    init_scale: float = 1.0  # prompt rows drawn from N(0, init_scale^2)
    stage1_epochs: int = 50
    stage2_epochs: int = 100
    lr: float = 1e-3  # Adam, both stages
    batch_size: int = 32
    tau: float = 0.1  # SupCon temperature (not given in the paper; 0.07-0.1 in reference implementations)
    supcon_lambda: float = 0.0  # weight of challenging positives with another fine label
    k_dirs: int = 3  # d* = top-k right singular vectors
    lambda_dir: float = 0.1
    lambda_reg: float = 0.1
    layer: int = 0  # readout: output of decoder block `layer` (hidden_states[layer + 1])
    normalise_h: bool = False  # L2-normalise h inside L_dir and L_reg (SupCon always normalises)
    # L_dir as the paper has it (-projection, unbounded), or a hinge that stops pushing h along d* once the
    # projection (summed over the k directions) reaches this margin; on L2-normalised h it lies within +-2 sqrt(k)
    dir_margin: float | None = None
    # P_A in stage 2: frozen (the paper), or trained on with P_B as one prompt of m + n rows that starts as
    # [P_A, fresh P_B rows]; d* and the gate still come from stage 1's P_A
    stage2_p_a: Literal["frozen", "trained"] = "frozen"
    # which of stage 2's frames L_plan averages over: the challenging ones (the paper), or all of them, so the
    # prompt also learns the trajectories of the normal frames it will be applied to
    plan_frames: Literal["challenging", "all"] = "challenging"
    gate: GateSettings | None = None  # None: the prompts on every frame of the roadblock
    mixture: MixtureSettings | None = None  # None: a constant prompt, as the paper has it
    adapter: AdapterSettings | None = None  # the low-rank adapter recipe's update (no prompt rows then)
    # conditions whose kept edits of the training frames join the originals (clap augment): the same frames and
    # labels seen in rain or at dusk; never test frames (clap.partition.frames.assert_no_test_frames)
    train_conditions: tuple[str, ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        if self.m < 1 or self.n < 0 or self.k_dirs < 1:
            raise SettingsError(f"m >= 1, n >= 0 and k_dirs >= 1 are required, got m={self.m}, n={self.n}, "
                                f"k_dirs={self.k_dirs}")
        if self.tau <= 0 or self.lr <= 0 or self.init_scale <= 0:
            raise SettingsError(f"tau, lr and init_scale must be positive, got {self.tau}, {self.lr}, "
                                f"{self.init_scale}")
        if self.batch_size < 1 or self.stage1_epochs < 0 or self.stage2_epochs < 0 or self.layer < 0:
            raise SettingsError("batch_size >= 1 and stage1_epochs, stage2_epochs, layer >= 0 are required")
        if self.dir_margin is not None and self.dir_margin <= 0:
            raise SettingsError(f"dir_margin must be positive, got {self.dir_margin}")
        for name, allowed in (("stage2_p_a", ("frozen", "trained")), ("plan_frames", ("challenging", "all"))):
            if getattr(self, name) not in allowed:
                raise SettingsError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name, kind in _NESTED.items():
            value = getattr(self, name)
            if value is not None and not isinstance(value, kind):
                raise SettingsError(f"{name} must be a {kind.__name__} or None, got {type(value).__name__}")
        unknown = [c for c in self.train_conditions if c not in TRAIN_CONDITIONS]
        if unknown or len(set(self.train_conditions)) != len(self.train_conditions):
            raise SettingsError(f"train_conditions {list(self.train_conditions)}: expected distinct values of "
                                f"{TRAIN_CONDITIONS}")
        if self.adapter is not None and self.mixture is not None:
            raise SettingsError("an adapter takes no mixture: it changes the planner, not its prompt")


TRAIN_CONDITIONS = CONDITIONS  # the edits a method may train on: every condition an editor makes
_NESTED = {"gate": GateSettings, "mixture": MixtureSettings, "adapter": AdapterSettings}
