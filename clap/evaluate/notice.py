"""The explicit-notice baseline's hint text, versioned in prompts/notice.yaml."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

import prompts
from clap.errors import ClapError

# the prompts package's own file: the package is in every importer's code version (clap/version.py)
NOTICE_FILE = Path(prompts.__file__).resolve().parent / "notice.yaml"


def notice_hints(path: str | Path = NOTICE_FILE) -> dict[str, str]:
    """Roadblock kind -> hint text."""
    doc = yaml.safe_load(Path(path).read_text())
    hints = doc.get("hints") if isinstance(doc, dict) else None
    if not isinstance(hints, dict) or not all(isinstance(v, str) for v in hints.values()):
        raise ClapError(f"{path}: expected a mapping 'hints: {{kind: text}}'")
    return hints


def hint_words(text: str) -> list[str]:
    """The hint text as lower-case words (a backbone keeps the ones it has tokens for)."""
    return re.findall(r"[a-z_]+", text.lower())


def words_for_roadblocks(kinds: dict[str, str], hints: dict[str, str]) -> dict[str, list[str]]:
    """Roadblock id -> hint words, from the map's kind per roadblock."""
    missing = sorted({k for k in kinds.values() if k not in hints})
    if missing:
        raise ClapError(f"{NOTICE_FILE.name} has no hint for roadblock kinds {missing}")
    return {rb: hint_words(hints[kind]) for rb, kind in kinds.items()}
