"""The label vocabulary (prompts/taxonomy.yaml) and the labeling system text (prompts/labeling_system.md).

Both are versioned files whose digests enter every labeling cache key: a route is labelled again exactly when
the words the model is given change.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


import prompts
from clap.documents import read_yaml
from clap.errors import ClapError
from clap.hashing import file_digest, stable_hash

# the prompts package's own files: the package is in every importer's code version (clap/version.py)
PROMPTS = Path(prompts.__file__).resolve().parent
TAXONOMY_FILE = PROMPTS / "taxonomy.yaml"
SYSTEM_FILE = PROMPTS / "labeling_system.md"
AXES = ("longitudinal", "lateral", "component", "uncertainty")
# the paper's values (appendix A): a taxonomy without them cannot label what the paper labels
REQUIRED = {
    "longitudinal": ("stop_static", "yield_agent", "speed_adapt", "keep_speed"),
    "lateral": ("lane_keep", "nudge_out", "turn"),
    "component": ("yield_stop_high", "critical_obj_high", "odd_construction", "none"),
    "uncertainty": ("low", "medium", "high"),
}


@dataclass(frozen=True, slots=True)
class Taxonomy:
    values: dict[str, dict[str, str]]  # axis -> value -> meaning, in file order
    digest: str  # of the file's bytes

    def allowed(self, axis: str) -> tuple[str, ...]:
        return tuple(self.values[axis])

    def as_text(self) -> str:
        """The taxonomy as the model reads it: one line per value with its meaning."""
        lines = ["Taxonomy of segment labels (use these values only):"]
        for axis in AXES:
            lines.append(f"{axis}:")
            lines += [f"  - {value}: {meaning}" for value, meaning in self.values[axis].items()]
        return "\n".join(lines)


def load_taxonomy(path: str | Path = TAXONOMY_FILE) -> Taxonomy:
    path = Path(path)
    doc = read_yaml(path, "taxonomy file")
    if not isinstance(doc, dict):
        raise ClapError(f"{path}: expected a mapping with keys {', '.join(AXES)}")
    values: dict[str, dict[str, str]] = {}
    for axis in AXES:
        entry = doc.get(axis)
        if not isinstance(entry, dict) or not entry:
            raise ClapError(f"{path}: '{axis}' must map each label value to its meaning")
        for value, meaning in entry.items():
            if not isinstance(value, str) or not value.isidentifier() or "__" in value:
                raise ClapError(f"{path}: {axis} value {value!r} must be a snake_case word without '__' "
                                "(fine labels join the four values with '__')")
            if not isinstance(meaning, str) or not meaning.strip():
                raise ClapError(f"{path}: {axis} value {value!r} needs a one-line meaning")
        missing = [v for v in REQUIRED[axis] if v not in entry]
        if missing:
            raise ClapError(f"{path}: '{axis}' lacks the paper's value(s) {', '.join(missing)}")
        values[axis] = {str(k): str(v) for k, v in entry.items()}
    return Taxonomy(values, file_digest(path))


def system_text(path: str | Path = SYSTEM_FILE) -> str:
    path = Path(path)
    if not path.is_file():
        raise ClapError(f"labeling system text {path} does not exist")
    return path.read_text()


def instructions_hash(taxonomy: Taxonomy, system_path: str | Path = SYSTEM_FILE) -> str:
    """The hash every labeling row and cache key carries: the system text and the taxonomy together."""
    return stable_hash(file_digest(system_path), taxonomy.digest, length=16)
