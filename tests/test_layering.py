"""The library layer never imports Prefect (or the layers above it), its packages import each other in one direction
only, and it reads no environment at import time."""

from __future__ import annotations

import ast
import functools
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LIB_FILES = sorted((REPO / "clap").rglob("*.py"))
FORBIDDEN_IMPORTS = ("prefect", "tasks", "flows", "research", "benchmarks")


def _imports(tree: ast.AST) -> list[tuple[int, str]]:
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in ("import_module", "__import__"):
            if node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
                found.append((node.lineno, node.args[0].value))
    return found


# clap's packages from the bottom up: a module may import its own package and the layers below it, never a layer
# above or a sibling of its own layer (clap.train and clap.evaluate know nothing of each other; clap.jobs, which
# trains and then evaluates, sits above both)
LAYERS = (
    ("clap", "clap.errors", "clap.hashing", "clap.version", "clap.progress", "clap.gcpause", "clap.metrics",
     "clap.faults", "clap.conditions", "clap.file_lock"),
    ("clap.paths", "clap.catalog_spec", "clap.documents"),
    ("clap.catalog",),
    ("clap.lease",),  # one writer of a catalog at a time

    ("clap.navsim",),
    ("clap.labeling",),  # route labeling knows nothing of planners, prompts or training
    ("clap.sim",),
    ("clap.planner",),
    ("clap.partition",),
    ("clap.augment",),  # edits frames and records them; inherits the partition's labels, knows nothing of training
    ("clap.methods", "clap.prompting"),
    ("clap.train", "clap.evaluate"),
    ("clap.jobs",),
    ("clap.promote",),  # scores trained pairs on held-out frames and records which one each roadblock uses
    # the refresh's config and stage records: it names every stage, so it sits above them all; the doctor checks
    # what every stage wrote
    ("clap.refresh", "clap.doctor"),
    ("clap.v2x",),  # the service vehicles reach and its client: a front door over the registry and the inbox
)
DATA_PACKAGES = ("data_catalog", "prompts")  # declarations and prompt text any layer may read


@functools.cache
def _tree(path: Path) -> ast.Module:
    """A source file parsed once for every check of this file that reads it (the tree is only read)."""
    return ast.parse(path.read_text(), str(path))


def _unit(module: str) -> str:
    """The layered unit a module belongs to: its subpackage of clap (clap.train), or the module (clap.catalog)."""
    parts = module.split(".")
    return ".".join(parts[:2]) if len(parts) > 2 or (REPO / "clap" / parts[-1]).is_dir() else module


@functools.cache
def _library_graph() -> dict[str, frozenset[str]]:
    from clap.version import _imported_names

    graph = {}
    for path in LIB_FILES:
        module = ".".join(path.relative_to(REPO).with_suffix("").parts).removesuffix(".__init__")
        graph[module] = frozenset(_imported_names(path, module, REPO))
    return graph


def test_library_files_exist():
    assert len(LIB_FILES) > 10


def test_every_library_package_has_a_layer():
    units = {_unit(m) for m in _library_graph()}
    layered = {u for layer in LAYERS for u in layer}
    assert units == layered, f"unlayered: {sorted(units - layered)}; gone: {sorted(layered - units)}"


def test_library_packages_import_downwards_only():
    rank = {unit: i for i, layer in enumerate(LAYERS) for unit in layer}
    offenders = []
    for module, imports in _library_graph().items():
        mine = _unit(module)
        for name in imports:
            if name.split(".")[0] in DATA_PACKAGES:
                continue
            theirs = _unit(name)
            if theirs == mine or theirs == "clap":
                continue
            if rank[theirs] >= rank[mine]:
                offenders.append(f"{module} imports {name} ({theirs} is not below {mine})")
    assert not offenders, "\n".join(offenders)


def _assert_acyclic(graph: dict[str, set[str]]) -> None:
    """A depth-first walk of ``graph`` (module -> the first-party modules it imports) that fails on the first cycle."""
    state: dict[str, int] = {}

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for name in graph.get(module, ()):
            if name not in graph:
                continue
            if state.get(name) == 1:
                raise AssertionError("import cycle: " + " -> ".join([*path, module, name]))
            if name not in state:
                visit(name, [*path, module])
        state[module] = 2

    for module in graph:
        if module not in state:
            visit(module, [])


def test_the_module_graph_has_no_cycle():
    _assert_acyclic(_library_graph())


def test_the_layer_check_catches_an_upward_import(tmp_path):
    """The check reads real import statements: a training module importing the evaluation is an offence."""
    from clap.version import _imported_names

    bad = tmp_path / "clap" / "train" / "x.py"
    bad.parent.mkdir(parents=True)
    bad.write_text("def f():\n    from clap.evaluate.predict import predict_frames\n")
    assert "clap.evaluate.predict" in _imported_names(bad, "clap.train.x", REPO)


# The product from the top down to the library: a package may import the ones below it (the library from anywhere,
# the data packages from anywhere), never one above; the command line reaches the work through flows only.
PRODUCT = (
    ("clap_cli", "the `clap` command: flags to typed records, flows launched, results printed"),
    ("flows", "Prefect flows: one per stage, and the refresh over them; they compose tasks"),
    ("orchestration", "Prefect plumbing: the shared server, task runners, task runs, the catalog lease"),
    ("tasks", "Prefect tasks: thin wrappers with all policy (retries, cache key, timeout) on the decorator"),
    ("clap", "the library: typed records and plain functions, never Prefect"),
)
SKIPS = {("clap_cli", "tasks")}  # a command runs a flow, never a task by itself
HARNESSES = ("tests", "research", "benchmarks")  # test doubles, the research record, the benchmarks: never the product


def _product_files() -> dict[str, list[Path]]:
    return {top: sorted((REPO / top).rglob("*.py")) for top, _ in PRODUCT}


def _product_offences(files: dict[str, list[Path]], root: Path = REPO) -> list[str]:
    rank = {top: i for i, (top, _) in enumerate(reversed(PRODUCT))}
    offenders = []
    for top, paths in files.items():
        for path in paths:
            for line, name in _imports(_tree(path)):
                theirs = name.split(".")[0]
                where = f"{path.relative_to(root)}:{line} imports {name}"
                if theirs in HARNESSES:
                    offenders.append(f"{where} (a harness, not the product)")
                elif theirs in rank and (rank[theirs] > rank[top] or (top, theirs) in SKIPS):
                    offenders.append(f"{where} ({theirs} is not below {top})")
    return offenders


def test_product_packages_import_downwards_only_and_never_a_harness():
    offenders = _product_offences(_product_files())
    assert not offenders, "\n".join(offenders)


def test_the_product_check_catches_an_upward_import_a_skipped_layer_and_a_double(tmp_path):
    bad = {"tasks": "from flows.train import clap_flow\n", "clap_cli": "def f():\n    from tasks.train import commit\n",
           "flows": "from tests.fakes.editor import FakeEditor\n", "orchestration": "import clap.catalog\n"}
    files = {}
    for top, text in bad.items():
        (tmp_path / top).mkdir()
        (tmp_path / top / "x.py").write_text(text)
        files[top] = [tmp_path / top / "x.py"]
    found = _product_offences(files, tmp_path)
    assert len(found) == 3 and not any(f.startswith("orchestration") for f in found), found


def test_the_product_module_graph_has_no_cycle():
    from clap.version import _imported_names

    graph = {}
    for paths in _product_files().values():
        for path in paths:
            module = ".".join(path.relative_to(REPO).with_suffix("").parts).removesuffix(".__init__")
            graph[module] = _imported_names(path, module, REPO)
    _assert_acyclic(graph)


def layers_picture() -> str:
    """The layers as docs/design.md shows them, drawn from PRODUCT and LAYERS above (the ones this file enforces)."""
    lines = [f"{top:<14} {what}" for top, what in PRODUCT]
    lines += ["  its packages; each imports only the rows below its own, never a package on its row:"]
    lines += ["    " + "  ".join(layer) for layer in reversed(LAYERS)]
    return "\n".join(lines)


def test_the_design_doc_draws_the_enforced_layers():
    text = (REPO / "docs" / "design.md").read_text()
    start, end = "<!-- layers: drawn by tests/test_layering.py -->\n```\n", "\n```\n<!-- /layers -->"
    assert start in text and end in text, f"docs/design.md lacks the layers block; it reads:\n{layers_picture()}"
    shown = text.split(start, 1)[1].split(end, 1)[0]
    assert shown == layers_picture(), f"docs/design.md's layers are out of date; they should read:\n{layers_picture()}"


def test_clap_never_imports_prefect_or_upper_layers():
    offenders = []
    for path in LIB_FILES:
        for line, name in _imports(_tree(path)):
            if name.split(".")[0] in FORBIDDEN_IMPORTS:
                offenders.append(f"{path.relative_to(REPO)}:{line} imports {name}")
    assert not offenders, "\n".join(offenders)


def _module_level_env_reads(tree: ast.Module) -> list[int]:
    """Line numbers of os.environ / os.getenv uses outside any function body."""
    lines = []

    def visit(node: ast.AST, in_function: bool) -> None:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            in_function = True
        if not in_function:
            if isinstance(node, ast.Attribute) and node.attr in ("environ", "getenv", "environb"):
                lines.append(node.lineno)
            if isinstance(node, ast.Name) and node.id in ("environ", "getenv"):
                lines.append(node.lineno)
        for child in ast.iter_child_nodes(node):
            visit(child, in_function)

    visit(tree, False)
    return lines


def test_no_environment_reads_at_module_level_in_source():
    offenders = [
        f"{path.relative_to(REPO)}:{line}"
        for path in LIB_FILES
        for line in _module_level_env_reads(_tree(path))
    ]
    assert not offenders, "environment read at import time: " + ", ".join(offenders)


def test_the_source_check_catches_a_module_level_read():
    bad = ast.parse("import os\nLEVEL = os.environ.get('X')\ndef ok():\n    return os.getenv('Y')\n")
    assert _module_level_env_reads(bad) == [2]


@pytest.mark.slow  # fresh interpreters importing the whole tree: seconds each, not the edit loop's
def test_importing_every_library_module_reads_no_environment():
    # Import third-party dependencies first (they may read the environment),
    # then record every environment access made while clap's modules import.
    modules = [
        ".".join(p.relative_to(REPO).with_suffix("").parts).removesuffix(".__init__") for p in LIB_FILES
    ]
    script = textwrap.dedent(
        f"""
        import ast, importlib, os, sys, traceback
        from pathlib import Path
        repo = Path({str(REPO)!r})
        third_party = set()
        for p in (repo / "clap").rglob("*.py"):
            for node in ast.walk(ast.parse(p.read_text())):
                if isinstance(node, ast.Import):
                    third_party |= {{a.name for a in node.names}}
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    third_party.add(node.module)
        for name in sorted(third_party):
            if name.split(".")[0] not in ("clap", "data_catalog"):
                importlib.import_module(name)
        hits = []
        real = os.environ
        class Spy(dict):
            def _note(self):
                for frame in traceback.extract_stack()[:-2]:
                    if "/clap/" in frame.filename and str(repo) in frame.filename:
                        hits.append(f"{{frame.filename}}:{{frame.lineno}}")
            def __getitem__(self, k): self._note(); return real[k]
            def get(self, k, d=None): self._note(); return real.get(k, d)
            def __contains__(self, k): self._note(); return k in real
        os.environ = Spy(real)
        for m in {modules!r}:
            importlib.import_module(m)
        print("HITS", hits)
        """
    )
    result = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "HITS []" in result.stdout, result.stdout[-3000:]
