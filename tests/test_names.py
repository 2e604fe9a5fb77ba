"""Names say their room: no two classes of the product share a name, no module name comes three times in the
library (each package's settings.py aside), and no module is named like a top-level package, which would shadow it
when a file is loaded by path (a deployment entrypoint runs flows/<file>.py with flows/ first on sys.path)."""

from __future__ import annotations

import ast
from collections import Counter, defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PRODUCT = ("clap", "tasks", "flows", "orchestration", "clap_cli")
TOP_LEVEL = (*PRODUCT, "data_catalog", "prompts", "prefect", "torch", "typer")


def _modules(top: str) -> list[Path]:
    return sorted((REPO / top).rglob("*.py"))


def test_no_two_product_classes_share_a_name():
    where = defaultdict(list)
    for top in PRODUCT:
        for path in _modules(top):
            for node in ast.parse(path.read_text()).body:
                if isinstance(node, ast.ClassDef):
                    where[node.name].append(str(path.relative_to(REPO)))
    shared = {name: paths for name, paths in where.items() if len(paths) > 1}
    assert not shared, shared


def test_no_library_module_name_comes_three_times():
    names = Counter(p.name for p in _modules("clap") if p.name not in ("__init__.py", "settings.py"))
    assert not [n for n, k in names.items() if k >= 3], names.most_common(5)


def test_no_module_is_named_like_a_top_level_package():
    clash = [str(p.relative_to(REPO)) for top in PRODUCT for p in _modules(top) if p.stem in TOP_LEVEL]
    assert not clash, clash


def test_every_file_the_suite_runs_first_exists():
    """A renamed heavy test file would silently fall back to folder order and lengthen `make test`."""
    from tests.conftest import HEAVY_FIRST

    assert [p for p in HEAVY_FIRST if not (REPO / p).is_file()] == []
