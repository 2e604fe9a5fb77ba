"""Hostile refresh.yaml files through clap.refresh.config.load (what `clap refresh` and `clap serve` read).

Property: whatever the file holds, loading it gives a RefreshConfig or a ClapError whose message is one line that
names the file and the key (or says the file is not YAML or not a mapping); never another exception. Cases: the
config `clap refresh init` writes, with keys dropped, renamed, added and given hostile values (wrong types, NaN and
infinities, integers of hundreds of digits, NUL bytes, newlines, `~nobody` paths), its text cut or bit-flipped;
random YAML documents and random text, nesting past the parser's recursion and alias bombs. Once through the CLI,
too: `clap refresh --config BAD` exits 1 with one line. benchmarks/fuzz.py runs the same properties longer.
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st
from typer.testing import CliRunner

from clap.errors import ClapError
from clap.refresh.config import RefreshConfig, load
from clap.refresh.template import world_config
from tests.fixtures import fuzz_values as fv

MAX_MESSAGE = 2000


def fake_world(root: Path) -> Path:
    """The files `clap refresh init` and the config's checks look for (their contents are never read here)."""
    for need in ("maps/roadblocks.geojson", "oracle/labels.parquet", "navsim_logs/trainval/.keep"):
        (root / need).parent.mkdir(parents=True, exist_ok=True)
        (root / need).write_text("")
    return root


def _key_paths(cls: type, prefix: str = "") -> list[str]:
    """Every key of the config, dotted (``prompts.methods``), nested records included."""
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        path = f"{prefix}{f.name}"
        out.append(path)
        if dataclasses.is_dataclass(hints[f.name]):
            out += _key_paths(hints[f.name], f"{path}.")
    return out


KEYS = _key_paths(RefreshConfig)


# ------------------------------------------------------------------ the cases
class Doc:
    """A case: the file's text and how it was made (a short repr: hypothesis prints a failing one)."""

    __slots__ = ("text", "how")

    def __init__(self, text: str, how: str) -> None:
        self.text, self.how = text, how

    def __repr__(self) -> str:
        return f"Doc({self.how}; {len(self.text)} characters)"


_HOSTILE = st.one_of(
    fv.JSON_VALUES, fv.TEXTS, fv.INTS, fv.FLOATS,
    st.sampled_from(["~nobody-at-all/x", "~/x", "s3://bucket/x", "a\x00b", "line\nbreak", 10**400, -(10**400),
                     float("nan"), float("inf"), [], {}, None, True, "", " ", "0 3 * * *", "report", "rain, dusk"]),
    st.lists(fv.TEXTS, max_size=4),
    st.dictionaries(st.one_of(fv.SHORT_TEXTS, st.integers(-2, 2), st.none()), fv.JSON_VALUES, max_size=3),
)
_KEY_PATHS = st.sampled_from(KEYS)
_EDITS = st.lists(st.tuples(st.sampled_from(("set", "set", "drop", "add", "rename")), _KEY_PATHS, _HOSTILE,
                            fv.SHORT_TEXTS), min_size=1, max_size=3)


def _apply(tree: dict, edit: tuple) -> None:
    kind, dotted, value, name = edit
    *parents, key = dotted.split(".")
    node = tree
    for p in parents:
        if not isinstance(node.get(p), dict):
            node[p] = {}
        node = node[p]
    if kind == "set":
        node[key] = value
    elif kind == "drop":
        node.pop(key, None)
    elif kind == "add":
        node[name] = value
    elif kind == "rename" and key in node:
        node[name] = node.pop(key)


def _dump(tree: object) -> str:
    try:
        return yaml.safe_dump(tree, allow_unicode=True)
    except (yaml.YAMLError, UnicodeEncodeError, RecursionError):  # not representable: its repr, as a text
        return repr(tree)


@st.composite
def mutated_configs(draw, base: str) -> Doc:
    """The config `clap refresh init` writes, key edits applied, sometimes as text damage after."""
    tree = yaml.safe_load(base)
    edits = draw(_EDITS)
    for edit in edits:
        _apply(tree, edit)
    text = _dump(tree)
    damage = draw(st.sampled_from(("none", "none", "none", "cut", "flip", "lines")))
    if damage == "cut":
        text = text[: draw(st.integers(0, len(text)))]
    elif damage == "flip":
        k = draw(st.integers(0, max(len(text) - 1, 0)))
        text = text[:k] + draw(st.sampled_from(("'", '"', "[", "{", ":", "&a", "*a", "!!python/object", "\t", "\x00",
                                                "- ", "\n  ", "%"))) + text[k + 1:]
    elif damage == "lines":
        lines = text.splitlines()
        k = draw(st.integers(0, max(len(lines) - 1, 0)))
        text = "\n".join(lines[:k] + lines[k + 1:])
    shown = ", ".join(f"{kind} {dotted}" + (f"={fv_short(value)}" if kind == "set" else "")
                      for kind, dotted, value, _ in edits)
    return Doc(text, f"init config, {shown}, damage {damage}")


def fv_short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 40 else f"{text[:40]}..."


# YAML the parser builds without running code, but that a reader may not expect: dates, sets, binary, merges,
# anchors; nesting past Python's recursion limit; aliases that expand a few bytes into billions of values
ALIAS_BOMB = "catalog: [&a [x, x, x, x, x, x, x, x, x], " + ", ".join(
    f"&{c} [{', '.join([f'*{p}'] * 9)}]" for p, c in zip("abcdefgh", "bcdefghi")) + "]\n"
SPECIAL_YAML = (
    "catalog: 2024-01-01\nsources: {navsim_root: /tmp}\n",
    "catalog: !!binary aGVsbG8=\n",
    "catalog: !!set {a, b}\n",
    "? [a, b]\n: 1\n",
    "<<: {catalog: x}\nsources: {navsim_root: /tmp}\n",
    "catalog: !!python/object/apply:os.system [true]\n",
    "[" * 600 + "]" * 600,
    "a:\n" + "".join("  " * i + "- \n" for i in range(1, 400)),
    "{" * 600,
    ALIAS_BOMB,
    "catalog: x\n" * 3,
    "\ufeffcatalog: x\n",
    "",
    "---\n---\n",
    "catalog: 1e999\n",
    "labeling: {budget_usd: .nan}\n",
)


@st.composite
def random_documents(draw) -> Doc:
    kind = draw(st.sampled_from(("tree", "tree", "special", "text")))
    if kind == "special":
        return Doc(draw(st.sampled_from(SPECIAL_YAML)), "special YAML")
    if kind == "text":
        return Doc(draw(fv.TEXTS), "random text")
    tree = draw(st.one_of(fv.JSON_VALUES, st.dictionaries(st.sampled_from(KEYS + ["x"]), _HOSTILE, max_size=5)))
    return Doc(_dump(tree), "random YAML tree")


# ------------------------------------------------------------------ the property
def _names_what(message: str) -> bool:
    """A key of the config, or what is wrong with the file as a whole."""
    whole = ("not valid YAML", "not UTF-8 text", "the document expands", "the config:", "unknown key", "missing key")
    return any(k in message for k in KEYS) or any(w in message for w in whole)


def check_config(path: Path, doc: Doc) -> str:
    """Load the case's text as ``path``; the outcome's name, or an AssertionError saying what broke."""
    try:
        path.write_text(doc.text, encoding="utf-8", errors="surrogateescape")
    except (UnicodeEncodeError, ValueError):
        path.write_bytes(doc.text.encode("utf-8", "backslashreplace"))
    try:
        config = load(path)
    except ClapError as exc:
        message = str(exc)
        assert "\n" not in message and len(message) < MAX_MESSAGE, f"{len(message)} characters: {message[:300]!r}"
        assert message.startswith(f"{path}: "), message[:300]
        assert _names_what(message), message[:300]
        return "refused"
    assert isinstance(config, RefreshConfig)
    return "loaded"


@pytest.fixture(scope="module")
def config_paths(tmp_path_factory) -> tuple[Path, str]:
    root = tmp_path_factory.mktemp("fuzz-config")
    world = fake_world(root / "world")
    path = root / "ops" / "refresh.yaml"
    path.parent.mkdir()
    return path, world_config(world, path, quick=True)


_INIT: dict[str, st.SearchStrategy] = {}


def _mutated(base: str) -> st.SearchStrategy:
    if base not in _INIT:
        _INIT[base] = mutated_configs(base)
    return _INIT[base]


def test_the_init_config_loads(config_paths):
    path, base = config_paths
    assert check_config(path, Doc(base, "init config")) == "loaded"


@fv.fuzz_settings()
@given(data=st.data())
def test_mutated_init_configs_load_or_are_refused_by_key(config_paths, data):
    path, base = config_paths
    check_config(path, data.draw(_mutated(base), label="doc"))


@fv.fuzz_settings()
@given(doc=random_documents())
def test_random_documents_are_refused_in_one_line(config_paths, doc):
    check_config(config_paths[0], doc)


def test_a_budget_that_is_not_a_number_is_refused(config_paths):
    # a NaN budget compares false with every spend: it would never stop one
    path, base = config_paths
    assert "budget_usd: 5.0" in base
    for value in (".nan", ".inf"):
        path.write_text(base.replace("budget_usd: 5.0", f"budget_usd: {value}"))
        with pytest.raises(ClapError, match=r"labeling.budget_usd: expected a finite number"):
            load(path)


@pytest.mark.parametrize("text", ["[" * 600 + "]" * 600, ALIAS_BOMB])
def test_the_cli_refuses_a_bad_config_in_one_line(tmp_path, text):
    from clap_cli.main import app

    bad = tmp_path / "refresh.yaml"
    bad.write_text(text)
    result = CliRunner().invoke(app, ["refresh", "--config", str(bad)])
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 1 and len(lines) == 1, result.output[-2000:]
    assert "Traceback" not in result.output and "rerun with --debug" not in result.output, lines
    assert lines[0].startswith(f"error: {bad}: ") and len(lines[0]) < MAX_MESSAGE, lines[0][:300]
