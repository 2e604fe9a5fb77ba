"""Code versions for cache keys, derived from the import graph.

Prefect's TASK_SOURCE policy hashes only a task's own lines, so a change in the library code a task calls would not
invalidate its cache: a stale cache is a wrong result. The code version of a module here is a hash of its source
and of every first-party module it imports, directly or through others, found by reading the import statements
(those inside functions too) rather than a hand-kept list. A package contributes its ``__init__`` and the data
files beside it (``data_catalog/catalog.yaml``, ``prompts/*.yaml``). Computed once per process on first use,
never at import time.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import threading
from pathlib import Path

from clap import __version__

FIRST_PARTY = ("clap", "data_catalog", "prompts", "tasks", "orchestration", "flows", "clap_cli")
DATA_SUFFIXES = (".yaml", ".yml", ".md", ".txt")
# the folder holding the first-party top-level packages (the repository, or site-packages when installed)
ROOT = Path(__file__).resolve().parents[1]
# Python 3.11's AST constructor keeps a recursion counter that concurrent parses can corrupt ("AST constructor
# recursion depth mismatch", cpython#106905); flows compute code versions from several task threads at once
_PARSE_LOCK = threading.Lock()


def _module_file(name: str, root: Path) -> Path | None:
    base = root.joinpath(*name.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def _with_parents(name: str) -> list[str]:
    """``a.b.c`` -> [a, a.b, a.b.c]: importing a module runs every package above it."""
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts) + 1)]


def _imported_names(path: Path, module: str, root: Path) -> set[str]:
    """First-party modules named by the import statements anywhere in ``path`` (and literal import_module calls)."""
    is_package = path.name == "__init__.py"
    package = module if is_package else module.rpartition(".")[0]
    found: set[str] = set()
    source = path.read_text()
    with _PARSE_LOCK:
        tree = ast.parse(source, str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                target = f"{base}.{node.module}" if node.module else base
            else:
                target = node.module or ""
            found.add(target)
            # ``from package import name`` imports the submodule ``name`` when there is one
            found.update(f"{target}.{a.name}" for a in node.names if _module_file(f"{target}.{a.name}", root))
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None))
              in ("import_module", "__import__") and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)):
            found.add(node.args[0].value)
    return {n for n in found if n.split(".")[0] in FIRST_PARTY}


@functools.cache
def module_closure(*roots: str, root: Path = ROOT) -> tuple[str, ...]:
    """Every first-party module that importing ``roots`` can import, directly or through others, sorted."""
    seen: set[str] = set()
    stack = [p for name in roots for p in _with_parents(name)]
    while stack:
        name = stack.pop()
        if name in seen:
            continue
        path = _module_file(name, root)
        if path is None:
            continue  # a name inside a module (``from pkg.mod import thing``), not a module of its own
        seen.add(name)
        for imported in _imported_names(path, name, root):
            stack.extend(p for p in _with_parents(imported) if p not in seen)
    missing = [r for r in roots if r not in seen]
    if missing:
        raise ValueError(f"no first-party module {missing[0]!r} under {root}")
    return tuple(sorted(seen))


def code_files(*roots: str, root: Path = ROOT) -> list[Path]:
    """The source files of ``module_closure(*roots)``, with each package's data files."""
    files = []
    for name in module_closure(*roots, root=root):
        path = _module_file(name, root)
        files.append(path)
        if path.name == "__init__.py":
            files += sorted(p for p in path.parent.iterdir() if p.suffix in DATA_SUFFIXES and p.is_file())
    return files


@functools.cache
def code_version(*roots: str, root: Path = ROOT) -> str:
    """``<package version>+<hash of the sources of roots and of every first-party module they import>``."""
    h = hashlib.blake2b(digest_size=8)
    for path in code_files(*roots, root=root):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return f"{__version__}+{h.hexdigest()}"
