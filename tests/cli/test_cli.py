"""The clap command line: help everywhere, one-line errors, ingest summaries, catalog commands."""

from __future__ import annotations

import pickle
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import typer
from typer.testing import CliRunner

from clap_cli.main import app

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def _all_command_paths():
    group = typer.main.get_command(app)
    paths = [[]]

    def walk(cmd, prefix):
        for name, sub in getattr(cmd, "commands", {}).items():
            paths.append(prefix + [name])
            walk(sub, prefix + [name])

    walk(group, [])
    return paths


@pytest.mark.parametrize("path", _all_command_paths(), ids=lambda p: " ".join(p) or "clap")
def test_every_command_has_help(path):
    result = invoke(*path, "--help")
    assert result.exit_code == 0, result.output
    assert "Usage" in result.output


def test_expected_commands_exist():
    names = {" ".join(p) for p in _all_command_paths()}
    assert {"catalog list", "catalog show", "catalog history", "catalog export", "ingest", "demo",
            "world generate", "planner train", "planner predict", "planner diagnose", "prompts train", "evaluate",
            "label", "partition build", "partition report", "navsim fit-traces"} <= names


def test_errors_are_one_line_with_a_non_zero_exit(tmp_path):
    result = invoke("catalog", "show", "frame", "--catalog", tmp_path)
    assert result.exit_code == 1
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert lines == ["error: unknown dataset 'frame'; did you mean 'frames'?"]
    assert "Traceback" not in result.output


def test_debug_flag_lets_the_traceback_through(tmp_path):
    result = invoke("--debug", "catalog", "show", "frame", "--catalog", tmp_path)
    assert result.exit_code != 0 and result.exception is not None
    assert "did you mean 'frames'" in str(result.exception)


def test_ingest_with_a_bad_root_is_one_line(tmp_path):
    result = invoke("ingest", "--navsim-root", tmp_path / "missing", "--split", "mini", "--catalog", tmp_path / "cat")
    assert result.exit_code == 1 and "is not a directory" in result.output and "Traceback" not in result.output


@pytest.mark.usefixtures("prefect_harness")
def test_ingest_then_inspect_the_catalog(sample, tmp_path):
    cat = tmp_path / "cat"
    result = invoke("ingest", "--navsim-root", sample.root, "--split", sample.split,
                    "--roadblocks", sample.geofence, "--catalog", cat)
    assert result.exit_code == 0, result.output
    assert "3 logs (0 cached, 3 read), 92 of 92 frames, 47 samples, 8 routes, 1 quarantined" in result.output
    assert "kept_pose_only" in result.output and "CAM_F0" in result.output

    again = invoke("ingest", "--navsim-root", sample.root, "--split", sample.split,
                   "--roadblocks", sample.geofence, "--catalog", cat)
    assert "3 cached" in again.output and "unchanged: nothing committed" in again.output

    listing = invoke("catalog", "list", "--catalog", cat)
    assert listing.exit_code == 0 and "frames" in listing.output and "92" in listing.output

    shown = invoke("catalog", "show", "frames", "--catalog", cat, "--version", 0)
    assert shown.exit_code == 0, shown.output
    assert "92 rows" in shown.output and "tasks.ingest.commit" in shown.output and "navsim_logs/mini" in shown.output

    history = invoke("catalog", "history", "samples", "--catalog", cat)
    assert history.exit_code == 0 and "Overwrite" in history.output

    out = tmp_path / "routes.parquet"
    exported = invoke("catalog", "export", "routes", "--out", out, "--catalog", cat)
    assert exported.exit_code == 0 and pq.read_table(out).num_rows == 8


@pytest.mark.usefixtures("prefect_harness")
def test_ingest_exits_non_zero_only_when_nothing_could_be_ingested(sample, tmp_path):
    logs = Path(sample.root) / "navsim_logs" / sample.split
    first, *rest = sorted(logs.glob("*.pkl"))
    first.write_bytes(b"truncated")
    partial = invoke("ingest", "--navsim-root", sample.root, "--split", sample.split, "--catalog", tmp_path / "c1")
    assert partial.exit_code == 0 and "dropped_file" in partial.output
    for path in rest:
        path.write_bytes(pickle.dumps({"not": "a log"}))
    nothing = invoke("ingest", "--navsim-root", sample.root, "--split", sample.split, "--catalog", tmp_path / "c2")
    assert nothing.exit_code == 1
    assert "error: nothing could be ingested" in nothing.output


def test_demo_hands_its_flags_to_the_pipeline_as_the_refresh_config_it_writes(tmp_path, tiny_world, monkeypatch):
    """`clap demo`'s flags become the TemplateOptions its pipeline writes refresh.yaml from; the run itself, and what
    the command prints after it, are tests/flows/test_flow_demo.py's (which reruns `clap demo` on its world)."""
    from clap.errors import ClapError
    from clap.methods.registry import parse_methods
    from clap.refresh.config import load
    from clap.refresh.template import write_world_config

    # the demo's own methods include clap_aug, which trains on both conditions: rain alone is refused up front
    refused = invoke("demo", "--workdir", tmp_path / "demo", "--preset", "tiny", "--conditions", "rain")
    assert refused.exit_code == 1 and "clap_aug trains on dusk edits" in refused.output
    assert not (tmp_path / "demo").exists()
    handed = {}

    def pipeline(workdir, world_preset, seed, options, show_progress=True):
        handed.update(workdir=workdir, preset=world_preset.name, seed=seed, options=options)
        raise ClapError("stopped before any work")

    monkeypatch.setattr("flows.demo.demo_flow", pipeline)
    result = invoke("demo", "--workdir", tmp_path / "demo", "--preset", "tiny", "--seed", 1, "--quick",
                    "--conditions", "rain", "--methods", "default", "--stage2-epochs", 3)
    assert result.exit_code == 1 and "stopped before any work" in result.output
    options = handed["options"]
    assert (handed["workdir"], handed["preset"], handed["seed"]) == (str((tmp_path / "demo").resolve()), "tiny", 1)
    assert options.methods == parse_methods("default") and options.conditions == ("rain",) and options.world_views
    # which world the figures will be from, said first; seed 1 is not the world the presets were chosen on
    assert "world: preset 'tiny' seed 1" in result.output and "chosen on" not in result.output
    # the budget given on the command line is the one the config trains with, the quick one's other fields kept
    config = load(write_world_config(tiny_world, tmp_path / "refresh.yaml", options))
    s = config.prompts.settings
    assert (s.stage1_epochs, s.stage2_epochs, s.m) == (2, 3, 4)
    assert config.prompts.methods == parse_methods("default") and config.conditions == ("rain",)


@pytest.mark.parametrize("conditions", ["snow", "rain,rain", ","])
def test_demo_refuses_unknown_conditions_before_any_work(tmp_path, conditions):
    result = invoke("demo", "--workdir", tmp_path / "demo", "--preset", "tiny", "--conditions", conditions)
    assert result.exit_code == 1 and "expected some of rain, dusk" in " ".join(result.output.split())
    assert not (tmp_path / "demo").exists()


def test_demo_refuses_an_augmentation_method_without_its_conditions(tmp_path):
    result = invoke("demo", "--workdir", tmp_path / "demo", "--preset", "tiny", "--methods", "frozen,clap_aug",
                    "--conditions", "rain")
    assert result.exit_code == 1 and "method clap_aug trains on dusk edits" in " ".join(result.output.split())
    assert not (tmp_path / "demo").exists()


@pytest.mark.slow  # generates a world of its own: seconds
def test_world_generate_writes_a_world(tmp_path):
    result = invoke("world", "generate", "--preset", "tiny", "--seed", 2, "--out", tmp_path / "w")
    assert result.exit_code == 0, result.output
    assert "challenging frames in pretrain" in result.output
    again = invoke("world", "generate", "--preset", "tiny", "--out", tmp_path / "w")
    assert again.exit_code == 1 and "already holds a world" in again.output


def test_prefect_gets_time_to_migrate_a_new_database(monkeypatch):
    """A fresh PREFECT_HOME's first ephemeral start outlasted Prefect's 20 s default on a 2-core VM."""
    from prefect.settings import Settings

    from clap_cli.console import quiet_prefect as _quiet_prefect

    monkeypatch.delenv("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", raising=False)
    _quiet_prefect()
    # read back through Prefect's own settings model, so a misspelt variable name fails here
    assert Settings().server.ephemeral.startup_timeout_seconds >= 120

    monkeypatch.setenv("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "45")
    _quiet_prefect()
    assert Settings().server.ephemeral.startup_timeout_seconds == 45  # the user's own setting wins


def test_a_settings_file_is_the_prompts_section_and_its_errors_are_one_line(tmp_path, tiny_world):
    """`clap prompts train --settings` reads the `prompts:` section a refresh.yaml holds; its flags override it."""
    from clap.errors import ClapError
    from clap.refresh.template import write_world_config
    from clap_cli.resolve import prompts_record

    good = tmp_path / "good.yaml"
    good.write_text("prompts:\n  methods: [frozen, clap]\n  seeds: 2\n"
                    "  settings: {stage2_epochs: 200, gate: {threshold: 0.8}}\n")
    record = prompts_record(good, stage1_epochs=7)
    s = record.settings
    assert (s.stage1_epochs, s.stage2_epochs, s.gate.threshold) == (7, 200, 0.8)
    assert record.methods == ("frozen", "clap") and record.seeds == 2
    assert prompts_record(good, methods="demo", seeds=1).methods[-1] == "clap_aug"  # a list name, expanded
    # a refresh.yaml is such a file: the same record its refresh trains with
    refresh = write_world_config(tiny_world, tmp_path / "ops" / "refresh.yaml", quick=True)
    from clap.refresh.config import load

    assert prompts_record(refresh) == load(refresh).prompts
    typo = tmp_path / "typo.yaml"
    typo.write_text("prompts:\n  settings: {stage2_epoch: 200}\n")
    result = invoke("prompts", "train", "--world", tiny_world, "--settings", typo)
    assert result.exit_code == 1 and len(result.output.strip().splitlines()) == 1
    assert "unknown key 'prompts.settings.stage2_epoch'; did you mean 'prompts.settings.stage2_epochs'?" in \
        " ".join(result.output.split())
    wrong = tmp_path / "wrong.yaml"
    for text, expected in (("stage2_epochs: 200\n", "expected a `prompts:` section"),
                           ("prompts: {settings: {lr: fast}}\n", "prompts.settings.lr: expected a number"),
                           ("prompts: {settings: {dir_margin: x}}\n", "prompts.settings.dir_margin: expected a number"),
                           ("prompts: {settings: {gate: {threshold: 2.0}}}\n", r"gate.threshold must lie in \(0, 1\)"),
                           ("prompts: {settings: {mixture: {k: '4'}}}\n", "prompts.settings.mixture.k: expected an integer"),
                           ("prompts: {settings: {mixture: 4}}\n", "prompts.settings.mixture: expected a mapping"),
                           ("prompts: {seeds: 0}\n", "prompts.seeds: expected an integer >= 1"),
                           ("prompts: {methods: [clap, clap_agu]}\n", "prompts.methods: unknown method 'clap_agu'")):
        wrong.write_text(text)
        with pytest.raises(ClapError, match=expected):
            prompts_record(wrong)
    # a bad flag beside a good file names the flag, not the file
    with pytest.raises(ClapError, match="^--m: m >= 1"):
        prompts_record(good, m=0)
    with pytest.raises(ClapError, match="--protocol: expected one of 'test', 'validation'"):
        prompts_record(None, protocol="train")


def test_vlm_options_are_refused_for_the_reference_planner(tmp_path):
    world = tmp_path / "world"
    (world / "maps").mkdir(parents=True)
    (world / "oracle").mkdir()
    (world / "maps" / "roadblocks.geojson").write_text("{}")
    (world / "oracle" / "labels.parquet").write_text("")
    result = invoke("planner", "train", "--world", world, "--catalog", tmp_path / "c", "--front-size", "224x448")
    assert result.exit_code == 1 and "--front-size: for a VLM backbone" in result.output
    result = invoke("planner", "train", "--world", world, "--backbone", "qwen2_5_vl")
    assert result.exit_code == 1 and "pass --model-dir" in result.output
