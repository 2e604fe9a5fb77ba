"""World presets: sizes only. The scenario parameters live in clap/sim/scenarios.py and are fixed."""

from __future__ import annotations

from dataclasses import dataclass

from clap.errors import ClapError
from clap.sim.scenarios import SCENARIO_TYPES


@dataclass(frozen=True, slots=True)
class WorldPreset:
    name: str
    scenario_roadblocks_per_type: int  # on the main road, each followed by an ordinary roadblock
    suburb_roadblocks: int  # an ordinary-only road that only pretraining logs drive
    pretrain_logs: int  # suburb logs: ordinary driving only
    pretrain_traversals: int  # per scenario roadblock: the long tail the planner sees in pretraining
    pretrain_log_roadblocks: tuple[int, int]  # a suburb log crosses this many roadblocks (inclusive)
    trainval_traversals: int  # per scenario roadblock
    test_traversals: int
    width: int = 128
    height: int = 72
    # which long-tail types the main road has, laid out in the order given (None: all of them, in SCENARIO_TYPES')
    scenario_types: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if self.scenario_types is not None:
            unknown = [t for t in self.scenario_types if t not in SCENARIO_TYPES]
            if unknown or not self.scenario_types or len(set(self.scenario_types)) != len(self.scenario_types):
                raise ClapError(f"scenario_types {self.scenario_types!r}: expected distinct names out of "
                                f"{', '.join(SCENARIO_TYPES)}")
        if self.width < 32 or self.height < 18:
            raise ClapError(f"image size {self.width}x{self.height} is too small; use at least 32x18")


# the first three of the table (docs/world.md), not chosen by any result
FIRST_THREE_TYPES = SCENARIO_TYPES[:3]

PRESETS = {
    # the tests' world: three long-tail types, as in intro, so that a whole pipeline runs in seconds
    "tiny": WorldPreset("tiny", 1, 4, 4, 1, (2, 3), 1, 1, width=64, height=36, scenario_types=FIRST_THREE_TYPES),
    "demo": WorldPreset("demo", 1, 24, 60, 2, (3, 6), 3, 5),
    # a newcomer's first run (`make demo`): three of the six long-tail types, a smaller suburb and two test
    # traversals, so that the whole pipeline and the paper's question fit in minutes on two cores
    "intro": WorldPreset("intro", 1, 12, 30, 2, (3, 6), 3, 2, scenario_types=FIRST_THREE_TYPES),
    "bench": WorldPreset("bench", 7, 60, 240, 2, (3, 6), 3, 5),
}


def preset(name: str, width: int | None = None, height: int | None = None) -> WorldPreset:
    try:
        base = PRESETS[name]
    except KeyError:
        raise ClapError(f"unknown world preset {name!r}; expected one of {sorted(PRESETS)}") from None
    if width is None and height is None:
        return base
    from dataclasses import replace

    return replace(base, width=width or base.width, height=height or base.height)
