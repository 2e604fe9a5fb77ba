"""The promotion rule: better on the held-out hard frames, no worse than a tolerance on the normal ones, and no more
collisions than the current pair."""

from __future__ import annotations

import math
from dataclasses import dataclass

from clap.errors import ClapError


@dataclass(frozen=True, slots=True)
class PromotionRule:
    # the candidate's hard ADE must be below (1 - min_gain) x the current pair's: 0 asks for any improvement
    min_gain: float = 0.0
    # its normal ADE may exceed the current pair's by at most this share: prompts that buy hard frames with the
    # normal ones (most frames a vehicle sees) are not shipped
    normal_tolerance: float = 0.02

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_gain < 1.0:
            raise ClapError(f"min_gain {self.min_gain} is outside [0, 1)")
        if not 0.0 <= self.normal_tolerance <= 1.0:
            raise ClapError(f"normal_tolerance {self.normal_tolerance} is outside [0, 1]")


@dataclass(frozen=True, slots=True)
class Scores:
    """ADE@4s of one pair (or the frozen planner) on one roadblock's held-out frames."""

    hard_ade: float
    normal_ade: float
    n_hard: int
    n_normal: int
    # the share of the held-out frames with a whole annotated scene whose plan collides at fault, over n_scored
    # of them (None: no annotations to check against)
    collision_rate: float | None = None
    n_scored: int = 0


@dataclass(frozen=True, slots=True)
class Verdict:
    promote: bool
    reason: str


def decide(candidate: Scores, current: Scores, rule: PromotionRule) -> Verdict:
    """Whether ``candidate`` replaces ``current``; both were measured on the same held-out frames."""
    if (candidate.n_hard, candidate.n_normal) != (current.n_hard, current.n_normal):
        raise ClapError(f"the candidate was scored on {candidate.n_hard} hard / {candidate.n_normal} normal frames "
                        f"and the current pair on {current.n_hard} / {current.n_normal}: not the same frames")
    if candidate.n_hard == 0:
        return Verdict(False, "no held-out hard frames to judge the candidate on")
    if not math.isfinite(candidate.hard_ade) or (candidate.n_normal and not math.isfinite(candidate.normal_ade)):
        return Verdict(False, "the candidate's held-out ADE is not finite")
    if not math.isfinite(current.hard_ade) or current.hard_ade <= 0.0:
        return Verdict(False, f"the current pair's held-out hard ADE is {current.hard_ade}: nothing to improve on")
    if candidate.n_normal and (not math.isfinite(current.normal_ade) or current.normal_ade <= 0.0):
        return Verdict(False, f"the current pair's held-out normal ADE is {current.normal_ade}: no tolerance to "
                              "measure a regression against")
    if (candidate.collision_rate is not None and current.collision_rate is not None
            and candidate.collision_rate > current.collision_rate):
        # an ADE gain bought by driving into the scene is no gain: refused whatever the ADE says
        return Verdict(False, f"collisions on {candidate.collision_rate:.1%} of {candidate.n_scored} scored frames "
                              f"against the current pair's {current.collision_rate:.1%}")
    bar = current.hard_ade * (1.0 - rule.min_gain)
    change = candidate.hard_ade / current.hard_ade - 1.0
    if candidate.hard_ade >= bar:
        return Verdict(False, f"hard ADE {candidate.hard_ade:.3f} m against {current.hard_ade:.3f} m ({change:+.1%}); "
                              f"needs below {bar:.3f} m")
    if candidate.n_normal:
        limit = current.normal_ade * (1.0 + rule.normal_tolerance)
        normal = candidate.normal_ade / current.normal_ade - 1.0
        if candidate.normal_ade > limit:
            return Verdict(False, f"hard ADE {change:+.1%}, but normal ADE {candidate.normal_ade:.3f} m against "
                                  f"{current.normal_ade:.3f} m ({normal:+.1%}; tolerance "
                                  f"{rule.normal_tolerance:+.1%})")
        return Verdict(True, f"hard ADE {change:+.1%} ({candidate.hard_ade:.3f} m against {current.hard_ade:.3f} m), "
                             f"normal {normal:+.1%}")
    return Verdict(True, f"hard ADE {change:+.1%} ({candidate.hard_ade:.3f} m against {current.hard_ade:.3f} m); "
                         "no normal frames held out")
