"""Cache keys see the code a task runs: its code version is derived from the import graph, and covers every
first-party module the task's module really imports."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from clap.version import code_files, code_version, module_closure

REPO = Path(__file__).resolve().parents[2]
TASK_MODULES = sorted(f"tasks.{p.stem}" for p in (REPO / "tasks").glob("*.py") if p.stem != "__init__")

# Runs in a fresh interpreter: every import statement executed while the named modules import, as
# (importer, imported module) pairs, first-party modules only.
_RECORDER = textwrap.dedent("""
    import builtins, importlib, importlib.util, json, sys
    FIRST = {first!r}
    edges = set()
    real = builtins.__import__

    def record(name, globals=None, locals=None, fromlist=(), level=0):
        module = real(name, globals, locals, fromlist, level)
        scope = globals if globals is not None else sys._getframe(1).f_globals  # a bare __import__(name) call
        importer = scope.get("__name__", "")
        package = scope.get("__package__") or importer
        target = importlib.util.resolve_name("." * level + name, package) if level else name
        names = [target] + [f"{{target}}.{{f}}" for f in fromlist or () if f"{{target}}.{{f}}" in sys.modules]
        for n in names:
            if n.split(".")[0] in FIRST and importer.split(".")[0] in FIRST:
                edges.add((importer, n))
        return module

    builtins.__import__ = record
    for name in {modules!r}:
        importlib.import_module(name)
    print("EDGES", json.dumps(sorted(edges)))
""")


def _runtime_edges(modules: list[str], cwd: Path, first: tuple[str, ...]) -> dict[str, set[str]]:
    script = _RECORDER.format(first=list(first), modules=modules)
    result = subprocess.run([sys.executable, "-c", script], cwd=cwd, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    line = next(x for x in result.stdout.splitlines() if x.startswith("EDGES "))
    graph: dict[str, set[str]] = {}
    for importer, imported in json.loads(line.removeprefix("EDGES ")):
        graph.setdefault(importer, set()).add(imported)
    return graph


def _reachable(graph: dict[str, set[str]], root: str) -> set[str]:
    seen, stack = set(), [root]
    while stack:
        m = stack.pop()
        if m not in seen:
            seen.add(m)
            stack.extend(graph.get(m, ()))
    return seen


@pytest.mark.slow  # fresh interpreters importing the whole tree: seconds each, not the edit loop's
def test_every_module_a_task_imports_is_in_its_code_version():
    graph = _runtime_edges(TASK_MODULES, REPO, ("clap", "data_catalog", "prompts", "tasks", "flows"))
    for task in TASK_MODULES:
        missing = _reachable(graph, task) - set(module_closure(task))
        assert not missing, f"{task}'s code version misses {sorted(missing)}"


def test_every_cached_task_keys_on_its_own_module_graph():
    """A module with a cache_key_fn derives its code version from its own import graph, not a hand-kept list."""
    for path in sorted((REPO / "tasks").glob("*.py")):
        source = path.read_text()
        if "cache_key_fn" not in source:
            continue
        calls = [n for n in ast.walk(ast.parse(source)) if isinstance(n, ast.Call)
                 and getattr(n.func, "id", None) == "code_version"]
        assert calls and all(len(c.args) == 1 and getattr(c.args[0], "id", None) == "__name__" for c in calls), path


def _tree(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    return root


def test_a_change_anywhere_in_the_import_graph_changes_the_code_version(tmp_path):
    root = _tree(tmp_path, {
        "clap/__init__.py": "",
        "clap/a.py": "def run():\n    from clap.b import helper\n    return helper()\n",  # imported inside a function
        "clap/b.py": "from clap import c\n\ndef helper():\n    return c.VALUE\n",
        "clap/c.py": "VALUE = 1\n",
        "clap/unrelated.py": "VALUE = 2\n",
        "data_catalog/__init__.py": "", "data_catalog/catalog.yaml": "version: 1\n",
        "clap/d.py": "import data_catalog\n",
    })
    assert set(module_closure("clap.a", root=root)) == {"clap", "clap.a", "clap.b", "clap.c"}
    before = code_version("clap.a", root=root)
    (root / "clap" / "unrelated.py").write_text("VALUE = 3\n")
    assert code_version.__wrapped__("clap.a", root=root) == before
    (root / "clap" / "c.py").write_text("VALUE = 4\n")  # two imports away from the root
    assert code_version.__wrapped__("clap.a", root=root) != before
    # a package's data files are part of it
    assert root / "data_catalog" / "catalog.yaml" in code_files("clap.d", root=root)


def test_the_check_fails_for_an_import_the_graph_cannot_see(tmp_path):
    """A module imported by a computed name escapes the static graph: the runtime check reports it."""
    root = _tree(tmp_path, {
        "clap/__init__.py": "",
        "clap/a.py": "NAME = 'clap.' + 'hidden'\n__import__(NAME)\n",
        "clap/hidden.py": "VALUE = 1\n",
    })
    graph = _runtime_edges(["clap.a"], root, ("clap",))
    missing = _reachable(graph, "clap.a") - set(module_closure("clap.a", root=root))
    assert missing == {"clap.hidden"}
