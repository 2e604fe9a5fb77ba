"""Build a labeler from a plain, hashable spec (what a Prefect task is given), and the default labeler."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Literal

from clap.errors import ClapError
from clap.labeling.base import SegmentLabeler
from clap.labeling.kinematic import KinematicLabeler, KinematicSettings
from clap.labeling.request import LabelingInstructions
from clap.labeling.settings import LabelSettings
from clap.labeling.taxonomy import SYSTEM_FILE, TAXONOMY_FILE, load_taxonomy, instructions_hash, system_text

LabelerKind = Literal["claude", "kinematic"]
LABELERS: tuple[LabelerKind, ...] = ("claude", "kinematic")


@dataclass(frozen=True, slots=True)
class LabelerSpec:
    kind: LabelerKind
    settings: LabelSettings = field(default_factory=LabelSettings)
    kinematic: KinematicSettings = field(default_factory=KinematicSettings)
    taxonomy_file: str = str(TAXONOMY_FILE)
    system_file: str = str(SYSTEM_FILE)

    def __post_init__(self) -> None:
        if self.kind not in LABELERS:
            raise ClapError(f"unknown labeler {self.kind!r}; expected one of {', '.join(LABELERS)}")


def default_labeler() -> LabelerKind:
    """``claude`` when an API key is set, else the offline ``kinematic`` labeler (so the demo runs offline)."""
    return "claude" if os.environ.get("ANTHROPIC_API_KEY") else "kinematic"


def load_instructions(spec: LabelerSpec) -> LabelingInstructions:
    taxonomy = load_taxonomy(spec.taxonomy_file)
    return LabelingInstructions(system_text(spec.system_file), taxonomy, instructions_hash(taxonomy, spec.system_file))


def make_labeler(spec: LabelerSpec, client=None) -> SegmentLabeler:
    """``client``: an ``anthropic.Anthropic`` to use (default: one from ANTHROPIC_API_KEY / ANTHROPIC_BASE_URL)."""
    if spec.kind == "kinematic":
        return KinematicLabeler(spec.kinematic, load_instructions(spec))
    if spec.settings.mode == "batch":
        from clap.labeling.batch import BatchLabeler

        return BatchLabeler(spec.settings, load_instructions(spec), client=client)
    from clap.labeling.claude import ClaudeLabeler

    return ClaudeLabeler(spec.settings, load_instructions(spec), client=client)
