"""Reading the text files clap ships and users edit (the labeler's taxonomy, the editor's instructions): a missing
file or broken YAML is one line naming the file."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from clap.errors import ClapError


def read_yaml(path: str | Path, what: str) -> Any:
    """The document in ``path``; ``what`` names the file in the error (``taxonomy file``)."""
    path = Path(path)
    try:
        return yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ClapError(f"{what} {path} does not exist") from None
    except yaml.YAMLError as exc:
        raise ClapError(f"{path}: not valid YAML ({exc})") from None
