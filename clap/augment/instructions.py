"""The edit instructions (prompts/augment.yaml): one per condition, a negative prompt, and the file's digest."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Mapping


import prompts
from clap.augment.presets import CONDITIONS
from clap.documents import read_yaml
from clap.errors import ClapError
from clap.hashing import file_digest

AUGMENT_FILE = Path(prompts.__file__).resolve().parent / "augment.yaml"


@dataclass(frozen=True, slots=True)
class EditInstructions:
    by_condition: Mapping[str, str]
    negative: str
    digest: str  # of the file's bytes: in the cache key of every edit an instruction-following editor makes

    def instruction(self, condition: str) -> str:
        try:
            return self.by_condition[condition]
        except KeyError:
            raise ClapError(f"the edit instructions have no condition {condition!r}; they have "
                            f"{', '.join(self.by_condition)}") from None


def load_instructions(path: str | Path = AUGMENT_FILE) -> EditInstructions:
    path = Path(path)
    doc = read_yaml(path, "edit instruction file")
    conditions = (doc or {}).get("conditions") if isinstance(doc, dict) else None
    if not isinstance(conditions, dict):
        raise ClapError(f"{path}: expected a mapping with a 'conditions' mapping ({', '.join(CONDITIONS)})")
    out = {}
    for name in CONDITIONS:
        text = (conditions.get(name) or {}).get("instruction") if isinstance(conditions.get(name), dict) else None
        if not isinstance(text, str) or not text.strip():
            raise ClapError(f"{path}: condition {name!r} needs a non-empty 'instruction'")
        out[name] = " ".join(text.split())
    negative = doc.get("negative", " ")
    if not isinstance(negative, str):
        raise ClapError(f"{path}: 'negative' must be a string")
    # true CFG needs a negative prompt even when it says nothing (design.md): never pass an empty one
    return EditInstructions(MappingProxyType(out), " ".join(negative.split()) or " ", file_digest(path))
