"""The methods the evaluation compares, in one registry: name -> training recipe, the settings it changes, its scope.

A run's ClapSettings carry the budget (prompt rows, epochs) that every method shares; a method changes only how it
trains and applies its prompts (learning rate, batch size, per-frame rule, ...), never the budget, so that methods
compared in one run had the same rows and epochs. `clap` is the paper's method with this project's changes
(docs/method.md says what they are, research/journal.md the validation evidence for each); `clap_paper` is the
paper's recipe read literally; the product's default is `PRODUCT_METHOD` (below). Every rule or loss `clap` adds is offered to the soft prompt too (`soft_prompt_mixture`: the frame-
conditioned prompt and the optimiser; `soft_prompt_gated`: the per-frame gate, which `clap_gated` keeps for CLAP),
so that a win is attributed to what earned it.

The registry's order is the report's order; the ablation and merged-scope tables read ``ablates`` and ``merges``.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Literal

from clap.conditions import CONDITIONS
from clap.errors import ClapError
from clap.methods.settings import AdapterSettings, ClapSettings, GateSettings, MixtureSettings, SettingsError
from clap.planner.capability import Capability

# The training recipes (clap/train/recipes.py): the paper's two stages, its two ablations, the soft prompt, and a
# low-rank adapter of the planner's attention in place of any prompt (clap/train/adapter.py)
Recipe = Literal["clap_paper", "clap_paper_no_stage1", "clap_paper_random_dir", "soft_prompt", "low_rank_adapter"]
RECIPES: tuple[Recipe, ...] = ("clap_paper", "clap_paper_no_stage1", "clap_paper_random_dir", "soft_prompt",
                               "low_rank_adapter")
PROMPT_RECIPES: tuple[Recipe, ...] = RECIPES[:4]  # those that train prompts (batched over configurations)
BUDGET_FIELDS = ("m", "n", "stage1_epochs", "stage2_epochs", "seed")
_SETTINGS_FIELDS = frozenset(f.name for f in dataclasses.fields(ClapSettings))


@dataclass(frozen=True)
class Method:
    name: str
    recipe: Recipe | None  # None: nothing is trained (frozen, notice)
    changes: Mapping[str, object] = field(default_factory=dict)  # ClapSettings fields and their values
    merged: bool = False  # one prompt set trained on every roadblock at once and applied everywhere
    default: bool = False  # run by `clap demo` and `clap prompts train` unless --methods says otherwise
    ablates: str | None = None  # the method whose stage this one ablates (Table 2)
    merges: str | None = None  # the per-roadblock method this one trains once over every roadblock
    needs: frozenset[Capability] = frozenset()  # what the backbone must be able to do (refused before training)

    def __post_init__(self) -> None:
        unknown = sorted(set(self.changes) - _SETTINGS_FIELDS)
        if unknown:
            raise SettingsError(f"method {self.name!r} changes unknown settings {unknown}")
        budget = sorted(set(self.changes) & set(BUDGET_FIELDS))
        if budget:
            raise SettingsError(f"method {self.name!r} may not change the run's budget {budget}")
        if self.recipe is not None and self.recipe not in RECIPES:
            raise SettingsError(f"method {self.name!r}: no training recipe {self.recipe!r}; expected one of "
                                f"{RECIPES}")

    @property
    def trained(self) -> bool:
        return self.recipe is not None

    def settings(self, base: ClapSettings) -> ClapSettings:
        """The run's settings with this method's changes."""
        return dataclasses.replace(base, **dict(self.changes))


def _trained_needs(changes: Mapping[str, object]) -> frozenset[Capability]:
    """Every trained recipe caches the prefix; the frame-conditioned prompt reads the cameras' mean rows; an adapter
    needs a backbone that applies one."""
    needs = {Capability.PREFIX_CACHE}
    if changes.get("mixture") is not None:
        needs.add(Capability.CAMERA_MEANS)
        if changes["mixture"].feature == "camera_status":
            needs.add(Capability.STATUS_ROWS)
    if changes.get("adapter") is not None:
        needs.add(Capability.WEIGHT_ADAPTER)
    return frozenset(needs)


def _method(name: str, recipe: Recipe | None, changes: Mapping[str, object] = MappingProxyType({}),
            **kwargs) -> Method:
    needs = _trained_needs(changes) if recipe is not None else frozenset()
    return Method(name, recipe, MappingProxyType(dict(changes)), needs=needs, **kwargs)


_OPTIMISER = {
    "lr": 1e-2,  # the paper's 1e-3 moves no prompt on this planner within the budget
    "batch_size": 8,  # a roadblock has 40-180 training frames: 32 gives 2-6 steps an epoch
    # rows drawn from N(0, 0.1^2): the blocks layer-normalise them, so the same Adam step turns a short row ten
    # times further than a N(0, 1) row
    "init_scale": 0.1,
}
# What `clap` changes from the paper's recipe (research/journal.md gives the validation evidence for each)
CLAP_CHANGES = MappingProxyType({
    **_OPTIMISER,
    "normalise_h": True,  # L_dir and L_reg on the unit sphere, as SupCon reads h; raw h lets -L_dir grow unbounded
    "dir_margin": 0.1,  # L_dir stops pulling h along d* once it has moved 0.1 there, leaving P_B to L_plan
    # stage 2 trains P_A on with P_B (one prompt that starts as [P_A, fresh P_B]): with P_A frozen, stage 2 moves half
    # the rows the soft prompt moves, and prompts on this planner are limited by reach
    "stage2_p_a": "trained",
    # the prompt conditioned on the frame: a constant prompt cannot both brake for one scene and leave another
    # alone; this one can, so it goes on every frame, without the gate. Its weights read the cameras and, since
    # issue 28, the ego's status and history (`camera_status`): the prompts were weakest where a stop must be timed
    "mixture": MixtureSettings(k=4),
    # and L_plan on every training frame, normal ones too, so the mixture learns to leave normal frames alone
    "plan_frames": "all",
})
# clap's frame-conditioned prompt and optimiser for the unconstrained soft prompt: only stage 1, d*, L_dir and L_reg
# differ
SOFT_MIXTURE_CHANGES = MappingProxyType({k: CLAP_CHANGES[k] for k in (*_OPTIMISER, "mixture", "plan_frames")})
# The per-frame gate: the prompts only where stage 1's view of the frame says "challenging", with p > 0.9
GATE = GateSettings(threshold=0.9)
# `clap` behind the gate, stage 2 on the gate's frames and L_plan on their hard ones
CLAP_GATED_CHANGES = MappingProxyType({**{k: v for k, v in CLAP_CHANGES.items() if k != "plan_frames"},
                                       "gate": GATE})

# A low-rank adapter of the planner's attention in place of a prompt, on the same frames and epochs (L_plan on every
# training frame, batch 8): how much of the fine-tuning bound a prompt leaves (research/journal.md, issue 15)
LORA_CHANGES = MappingProxyType({"lr": 1e-3, "batch_size": 8, "plan_frames": "all",
                                 "adapter": AdapterSettings(rank=4)})
# The adapter behind the soft prompt's per-frame gate (p > 0.9), trained on the frames the gate accepts: chosen on
# the development worlds' validation splits over p > 0.5 and 0.7, where it alone kept the normal frames next to an
# event (1.08x; issue 15 round 4). On the report worlds it did not (1.21x; research/journal.md, "The final table")
LORA_GATED_CHANGES = MappingProxyType({**LORA_CHANGES, "gate": GATE})

AUGMENTED = CONDITIONS
METHODS: Mapping[str, Method] = MappingProxyType({m.name: m for m in (
    _method("frozen", None, default=True),
    _method("notice", None, default=True),
    _method("soft_prompt", "soft_prompt", default=True),
    # the soft prompt (a constant prompt) with clap's optimiser and the gate
    _method("soft_prompt_gated", "soft_prompt", {**_OPTIMISER, "gate": GATE}),
    _method("soft_prompt_mixture", "soft_prompt", SOFT_MIXTURE_CHANGES, default=True),
    _method("merged", "clap_paper", merged=True, merges="clap_paper"),
    _method("clap_paper", "clap_paper", default=True),
    _method("clap_paper_no_stage1", "clap_paper_no_stage1", ablates="clap_paper"),
    _method("clap_paper_random_dir", "clap_paper_random_dir", ablates="clap_paper"),
    _method("clap_merged", "clap_paper", CLAP_CHANGES, merged=True, merges="clap", default=True),
    _method("clap", "clap_paper", CLAP_CHANGES, default=True),
    _method("clap_no_stage1", "clap_paper_no_stage1", CLAP_CHANGES, ablates="clap", default=True),
    _method("clap_random_dir", "clap_paper_random_dir", CLAP_CHANGES, ablates="clap", default=True),
    _method("clap_gated", "clap_paper", CLAP_GATED_CHANGES),
    # Table 3: clap and the soft prompt on each roadblock's original plus edited (rain, dusk) training frames, the
    # budget otherwise the same, so a gain under shifted conditions is the data's, not the method's
    _method("clap_aug", "clap_paper", {**CLAP_CHANGES, "train_conditions": AUGMENTED}),
    _method("soft_prompt_aug", "soft_prompt", {"train_conditions": AUGMENTED}),
    _method("lora", "low_rank_adapter", LORA_CHANGES),
    _method("lora_gated", "low_rank_adapter", LORA_GATED_CHANGES),
)})

# What `clap demo` and `clap prompts train` run unless told otherwise: the project's method, its ablations, the
# soft prompt with and without clap's frame-conditioned prompt, the merged scope and the paper's recipe for reference.
# benchmarks/clap_table.py runs every method: the gated ones and the paper's ablations too.
DEFAULT_METHODS = tuple(name for name, m in METHODS.items() if m.default)
ALL_METHODS = tuple(METHODS)
# what answers the paper's question in a newcomer's first run: the frozen planner, the plain soft prompt, CLAP as
# the paper gives it, CLAP as this project ships it, and CLAP on edited frames (`clap demo`'s default)
DEMO_METHODS = ("frozen", "soft_prompt", "clap_paper", "clap", "soft_prompt_mixture", "clap_aug")
# The method a refresh promotes, `clap promote` and the report's figures show unless told otherwise. Issue 28 set
# the rule: `clap` keeps this place only if it beats the soft prompt with the same frame conditioning on hard frames
# on at least 5 of the 6 report worlds. It did not (docs/method.md, the final table), so the default is the simpler
# method; `clap` stays one method among the others, and `clap_paper` keeps the paper's table.
PRODUCT_METHOD = "soft_prompt_mixture"
# names a --methods list may use for a whole list
METHOD_LISTS = {"demo": DEMO_METHODS, "default": DEFAULT_METHODS, "all": ALL_METHODS}


def method(name: str) -> Method:
    """The registered method ``name``; an unknown name is a one-line error with the nearest names."""
    try:
        return METHODS[name]
    except KeyError:
        close = difflib.get_close_matches(name, list(METHODS), n=2)
        hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise ClapError(f"unknown method {name!r}{hint} (known: {', '.join(METHODS)})") from None


def parse_methods(text: str | Iterable[str]) -> tuple[str, ...]:
    """Method names from a comma-separated list (or an iterable), each checked against the registry."""
    if isinstance(text, str) and text.strip() in METHOD_LISTS:
        return METHOD_LISTS[text.strip()]
    names = [m.strip() for m in (text.split(",") if isinstance(text, str) else text) if m.strip()]
    if not names:
        raise ClapError(f"no method given; expected some of {', '.join(METHODS)}")
    for name in names:
        method(name)
    return tuple(dict.fromkeys(names))


def method_order(names: Iterable[str]) -> list[str]:
    """``names`` in the registry's order, unregistered ones (rows of an older registry) after them."""
    present = set(names)
    return [m for m in METHODS if m in present] + sorted(present - set(METHODS))


def missing_edits(methods: Iterable[str], conditions: Iterable[str]) -> dict[str, list[str]]:
    """Method -> the conditions it trains on edits of that ``conditions`` leaves out: an augmentation method must
    not quietly train on fewer edits than its name says."""
    given = set(conditions)
    out = {}
    for name in methods:
        missing = [c for c in method(name).changes.get("train_conditions", ()) if c not in given]
        if missing:
            out[name] = missing
    return out


def shown_method(trained: Iterable[str], requested: str | None = None) -> str | None:
    """The method a report draws and a promotion proposes when the user names none: the product's method where it
    was trained, else the first trained prompt method in the registry's order (None when only frozen ran). A method
    the user names must have been trained."""
    present = [m for m in method_order(trained) if m != "frozen"]
    if requested is not None:
        if requested not in present:
            raise ClapError(f"method {requested!r} has no evaluation rows here; trained: {', '.join(present) or 'none'}")
        return requested
    return PRODUCT_METHOD if PRODUCT_METHOD in present else (present[0] if present else None)


def augmentation_pairs() -> tuple[tuple[str, str], ...]:
    """(method trained with edited frames, the same method without them), for Table 3."""
    out = []
    for m in METHODS.values():
        if m.changes.get("train_conditions"):
            plain = {k: v for k, v in m.changes.items() if k != "train_conditions"}
            twin = next((o.name for o in METHODS.values() if o.recipe == m.recipe and dict(o.changes) == plain
                         and not o.merged), None)
            if twin is not None:
                out.append((m.name, twin))
    return tuple(out)


def ablation_groups() -> dict[str, tuple[str, ...]]:
    """Method -> (itself, the methods that ablate it), for the ablation table."""
    return {base: (base, *(m.name for m in METHODS.values() if m.ablates == base))
            for base in dict.fromkeys(m.ablates for m in METHODS.values() if m.ablates)}


def scope_pairs() -> tuple[tuple[str, str], ...]:
    """(merged method, the per-roadblock method it merges), for the merged-scope table."""
    return tuple((m.name, m.merges) for m in METHODS.values() if m.merges)
