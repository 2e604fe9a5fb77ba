"""Trust boundaries: a path from a table row or a log never leads a write out of its root, a user's pickle never
runs code, the product's command line offers no test double, and a refresh whose parameters come through the
Prefect API cannot switch on trusted pickles."""

from __future__ import annotations

import os
import pickle
import shutil
from pathlib import Path

import pyarrow as pa
import pytest
from typer.testing import CliRunner

from clap.augment.export import export_augmented
from clap.augment.settings import EDITED_CAMERAS, AugmentSettings
from clap.augment.sources import edit_sources
from clap.augment.stage import augment_frames
from clap.augment.store import TABLE, commit_rows, current_rows, stage_rows
from clap.catalog import Catalog, Lineage
from clap.errors import ClapError, InputFormatError
from clap.paths import under_root
from tests.fakes.editor import FakeEditor

VICTIM = b"precious bytes nobody may overwrite"
PAYLOAD = b"what an attacker would put there"


@pytest.mark.parametrize("bad", ["../victim", "log/../../victim", "/etc/hostname", "", "..", "log\\..\\..\\x",
                                 "C:\\victim", "a\x00b", None, 3])
def test_a_path_that_leaves_its_root_is_refused_with_its_origin_named(tmp_path, bad):
    with pytest.raises(ClapError, match="frame tok-1, cam_f0") as info:
        under_root(tmp_path / "root", bad, "frame tok-1, cam_f0")
    assert str(tmp_path / "root") in str(info.value)


def test_a_path_under_its_root_is_joined_as_it_is(tmp_path):
    assert under_root(tmp_path, "log/CAM_F0/t.jpg", "x") == tmp_path / "log" / "CAM_F0" / "t.jpg"
    assert under_root(tmp_path, "log/./CAM_F0/t..jpg", "x") == tmp_path / "log" / "CAM_F0" / "t..jpg"


# ------------------------------------------------------------------ augmentation and export
@pytest.fixture(scope="module")
def ingested(tmp_path_factory):
    """The NAVSIM sample ingested into a catalog, its data set under <tmp>/data/ (one level deeper than the
    export below, so a '../' path from the data set and from the export lead to different files)."""
    from clap.navsim.staging import commit_ingest, ingest_config_hash, stage_log
    from clap.navsim.discover import discover_logs
    from clap.navsim.roadblocks import make_strategy
    from clap.navsim.sample import write_sample
    from clap.navsim.settings import IngestSettings

    base = tmp_path_factory.mktemp("trust")
    sample = write_sample(base / "data" / "navsim")
    cat = Catalog(base / "catalog")
    settings = IngestSettings(split=sample.split, strategy="geofence", geofence=str(sample.geofence))
    strategy = make_strategy("geofence", str(sample.geofence))
    staged = [stage_log(cat, ref, settings, strategy) for ref in discover_logs(sample.root, sample.split)]
    commit_ingest(cat, staged, settings, ingest_config_hash(settings, strategy), "tests", str(sample.root))
    return base, sample, cat


def _copy(ingested, tmp_path):
    """A private copy of the data set and its catalog, the frames rows pointing at the copy."""
    base, sample, cat = ingested
    shutil.copytree(base / "data", tmp_path / "data")
    shutil.copytree(cat.root, tmp_path / "catalog")
    mine = Catalog(tmp_path / "catalog")
    frames = mine.read_table("frames").to_pandas()
    frames["sensor_root"] = frames.sensor_root.str.replace(str(base), str(tmp_path), regex=False)
    _write(mine, "frames", frames)
    return mine, sample.split


def _write(cat: Catalog, name: str, df) -> None:
    """Rewrite a table as an older clap or a hand edit would have left it."""
    cat.write_table(name, pa.Table.from_pandas(df, preserve_index=False),
                    Lineage(producer="tests", code_version="tests", config_hash="by hand"))


def _victim(tmp_path) -> Path:
    victim = tmp_path / "victim.jpg"
    victim.write_bytes(VICTIM)
    return victim


def _everything(root: Path) -> dict[str, bytes]:
    return {str(p): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("how", ["relative", "absolute"])
def test_a_frames_row_pointing_outside_makes_augmentation_write_nothing_anywhere(ingested, tmp_path, how):
    cat, split = _copy(ingested, tmp_path)
    victim = _victim(tmp_path)
    sources = edit_sources(cat, split, None, None).head(2)
    token = sources.token.iloc[0]
    frames = cat.read_table("frames").to_pandas()
    # the sensor root is <tmp>/data/navsim/sensor_blobs/<split>: four levels up is <tmp>
    bad = "../../../../victim.jpg" if how == "relative" else str(victim)
    frames.loc[frames.token == token, "cam_f0"] = bad
    _write(cat, "frames", frames)
    rows = edit_sources(cat, split, None, None).head(2)
    assert rows.cam_f0.iloc[0] == bad  # the forged row is what the stage is handed
    before = _everything(tmp_path)
    with pytest.raises(ClapError, match=f"frame {token} of log .*cam_f0: path '{bad}' leaves"):
        augment_frames(cat.root, rows, FakeEditor(), AugmentSettings(conditions=("rain",)), current_rows(cat))
    assert victim.read_bytes() == VICTIM and not (tmp_path / "victim_rain.jpg").exists()
    assert _everything(tmp_path) == before  # nothing written, under the catalog or anywhere else


def test_a_split_that_leaves_the_mirror_is_refused_before_the_edit_is_written(ingested, tmp_path):
    cat, split = _copy(ingested, tmp_path)
    rows = edit_sources(cat, split, None, None).head(1)
    rows["split"] = "../../../../outside"
    before = _everything(tmp_path)
    with pytest.raises(ClapError, match=r"cam_f0 edit: path '\.\./\.\./\.\./\.\./outside/.*' leaves"):
        augment_frames(cat.root, rows, FakeEditor(), AugmentSettings(conditions=("rain",)), current_rows(cat))
    assert _everything(tmp_path) == before and not (tmp_path / "outside").exists()


def _augmented(cat: Catalog, split: str) -> None:
    rows, _ = augment_frames(cat.root, edit_sources(cat, split, None, None).head(3), FakeEditor(),
                             AugmentSettings(conditions=("rain",)), current_rows(cat))
    commit_rows(cat, [stage_rows(cat, rows)], "tests", {})


def test_a_log_pointing_outside_makes_export_write_nothing_anywhere(ingested, tmp_path):
    """The issue's attack: a log whose camera data_path climbs out (the frames table, written when the log was
    still clean or by an older clap, says nothing of it). Unchecked, export hard-links the data set's file at that
    path over the file outside --out."""
    cat, split = _copy(ingested, tmp_path)
    _augmented(cat, split)
    victim = _victim(tmp_path)
    (tmp_path / "data" / "victim.jpg").write_bytes(PAYLOAD)  # what the data set's side of the path holds
    log = sorted(set(current_rows(cat).log_name))[0]
    pkl = tmp_path / "data" / "navsim" / "navsim_logs" / split / f"{log}.pkl"
    frames = pickle.loads(pkl.read_bytes())
    # from <tmp>/export/sensor_blobs/<split>, three levels up is <tmp>; from the data set's, <tmp>/data
    frames[1]["cams"]["CAM_L1"]["data_path"] = "../../../victim.jpg"
    pkl.write_bytes(pickle.dumps(frames))
    before = _everything(tmp_path)
    with pytest.raises(ClapError, match=rf"log {log} .*CAM_L1 data_path: path '\.\./\.\./\.\./victim.jpg' leaves"):
        export_augmented(cat, "rain", split, tmp_path / "export", editor="fake", show_progress=False)
    assert victim.read_bytes() == VICTIM
    assert _everything(tmp_path) == before and not (tmp_path / "export").exists()


def test_an_edit_row_pointing_outside_the_mirror_is_not_exported(ingested, tmp_path):
    cat, split = _copy(ingested, tmp_path)
    _augmented(cat, split)
    (tmp_path / "secret.jpg").write_bytes(PAYLOAD)
    rows = current_rows(cat)
    # kept, by hand (the sample's tiny images fail the gate), and pointing two levels above the mirror
    rows.loc[0, ["status", EDITED_CAMERAS[0]]] = ["kept", "../../secret.jpg"]
    _write(cat, TABLE, rows)
    with pytest.raises(ClapError, match=r"augmented_frames row of frame .*cam_f0: path '\.\./\.\./secret.jpg'"):
        export_augmented(cat, "rain", split, tmp_path / "export", editor="fake", show_progress=False)
    assert not (tmp_path / "export").exists()


# ------------------------------------------------------------------ the world's weather
class _RunsCode:
    """A pickle that runs a shell command when loaded (what a trusted loader would do with it)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _world_json(root: Path) -> None:
    import dataclasses
    import json

    from clap.sim.presets import preset

    root.mkdir(parents=True, exist_ok=True)
    (root / "world.json").write_text(json.dumps({"preset": dataclasses.asdict(preset("tiny")), "seed": 3}))


def _test_logs():
    from clap.sim.presets import preset
    from clap.sim.world import _world, plan_logs

    tiny = preset("tiny")
    return tiny, [p for p in plan_logs(tiny, 3, _world(tiny, 3)) if p.split == "test"]


def test_render_weather_refuses_a_pickle_that_would_run_code(tmp_path):
    from clap_cli.main import app

    world = tmp_path / "world"
    _world_json(world)
    marker = tmp_path / "pwned"
    _, plans = _test_logs()
    for plan in plans:
        path = world / "navsim_logs" / "test" / f"{plan.log_name}.pkl"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(pickle.dumps([_RunsCode(marker)]))
    result = CliRunner().invoke(app, ["world", "render-weather", "--world", str(world), "--splits", "test"])
    assert result.exit_code == 1, result.output
    assert f"{plans[0].log_name}.pkl" in result.output and "is not allowed" in result.output, result.output
    assert not marker.exists()
    # and the renderer of one log, which the command's worker processes run, reads it the same way
    from clap.sim.world import render_log_weather

    tiny, _ = _test_logs()
    with pytest.raises(InputFormatError, match="is not allowed"):
        render_log_weather(tiny, 3, plans[0], str(world), ("rain",))
    assert not marker.exists()


def test_render_weather_never_writes_where_a_log_points_outside_the_world(tmp_path):
    from clap.sim.world import generate_log, render_log_weather

    tiny, plans = _test_logs()
    world = tmp_path / "world"
    generate_log(tiny, 3, plans[0], str(world))
    pkl = world / "navsim_logs" / "test" / f"{plans[0].log_name}.pkl"
    frames = pickle.loads(pkl.read_bytes())
    victim = tmp_path / "victim_rain.jpg"
    victim.write_bytes(VICTIM)
    # from <world>/sensor_blobs/test, three levels up is <tmp>; the rain image is written beside the name
    frames[0]["cams"]["CAM_F0"]["data_path"] = "../../../victim.jpg"
    pkl.write_bytes(pickle.dumps(frames))
    with pytest.raises(ClapError, match=r"frame .*CAM_F0 data_path: path '\.\./\.\./\.\./victim_rain.jpg' leaves"):
        render_log_weather(tiny, 3, plans[0], str(world), ("rain",), overwrite=("rain",))
    assert victim.read_bytes() == VICTIM
    assert not list(world.rglob("*_rain.jpg"))


# ------------------------------------------------------------------ no test double in the product
def test_the_fake_editor_is_no_product_editor(tmp_path):
    from clap.augment.editors import EDITOR_KINDS, EditorSpec
    from clap_cli.main import app

    assert "fake" not in EDITOR_KINDS
    with pytest.raises(ClapError, match="unknown editor 'fake'; expected one of classical, qwen"):
        EditorSpec("fake")
    for args in (["augment", "--editor", "fake"], ["augment", "export", "--condition", "rain", "--out",
                                                   str(tmp_path / "out"), "--editor", "fake"]):
        result = CliRunner().invoke(app, [*args, "--catalog", str(tmp_path / "cat")])
        assert result.exit_code == 1 and "'fake'" in result.output and "classical, qwen" in result.output, \
            result.output
    assert not (tmp_path / "out").exists()
    with pytest.raises(ImportError):
        __import__("clap.augment.fake")


# ------------------------------------------------------------------ trusted pickles and the Prefect API
def _trusting_config(tmp_path) -> Path:
    """A refresh config whose sources are trusted, over a folder with the files a config names (the refusal comes
    before any of them is read)."""
    import yaml

    from tests.refresh.test_refresh import write_config

    world = tmp_path / "world"
    for name in ("maps/roadblocks.geojson", "oracle/labels.parquet", "navsim_logs/test/.keep"):
        (world / name).parent.mkdir(parents=True, exist_ok=True)
        (world / name).write_text("")
    path = write_config(tmp_path, world, {"until": "ingest", "schedule": {"cron": "30 2 * * *"},
                                          "sources": {"trusted_pickle": True}})
    assert yaml.safe_load(path.read_text())["sources"]["trusted_pickle"] is True
    return path


def test_clap_serve_refuses_a_config_that_trusts_pickles(tmp_path):
    from clap_cli.main import app

    result = CliRunner().invoke(app, ["serve", "--config", str(_trusting_config(tmp_path))])
    assert result.exit_code == 1, result.output
    assert "trusted_pickle: true is refused" in result.output and "`clap serve`" in result.output, result.output
    assert "clap refresh --config" in result.output


def test_a_deployment_run_refuses_trusted_pickles_before_any_stage(tmp_path, monkeypatch):
    from clap.refresh.config import as_parameters, load
    from flows.refresh import refresh_flow

    params = as_parameters(load(_trusting_config(tmp_path)))
    assert params["sources"]["trusted_pickle"] is True
    # as the runner starts a deployment's run: prefect.runtime sees the deployment (here through its documented
    # override); nothing is ingested
    monkeypatch.setenv("PREFECT__RUNTIME__DEPLOYMENT__ID", "0a1b2c3d-0000-4000-8000-000000000001")
    with pytest.raises(ClapError, match="trusted_pickle: true is refused in a run of deployment 0a1b2c3d-.*"
                                        r"run the refresh by hand \(`clap refresh --config FILE`\)"):
        refresh_flow.fn(params)
    assert Catalog(tmp_path / "catalog").version("frames") is None


def test_clap_rerun_refuses_stored_parameters_that_trust_pickles(tmp_path, monkeypatch):
    """A failed run's parameters come back from the Prefect API: a run someone created there with trusted pickles
    is not rerun in this process, where no deployment would show."""
    import types
    import uuid

    import prefect.client.orchestration as orchestration

    from clap.refresh.config import as_parameters, load
    from clap_cli.main import app

    run_id = uuid.uuid4()
    stored = types.SimpleNamespace(id=run_id, flow_id=uuid.uuid4(), name="nightly-1", tags=[],
                                   parameters={"config": as_parameters(load(_trusting_config(tmp_path)))},
                                   state=types.SimpleNamespace(type=types.SimpleNamespace(value="FAILED"),
                                                               name="Failed"))

    class Client:
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def read_flow_run(self, flow_run_id):
            assert flow_run_id == run_id
            return stored

        def read_flow(self, flow_id):
            return types.SimpleNamespace(name="refresh")

    monkeypatch.setattr(orchestration, "get_client", lambda **kw: Client())
    result = CliRunner().invoke(app, ["rerun", str(run_id)])
    assert result.exit_code == 1, result.output
    assert f"trusted_pickle: true is refused in `clap rerun {run_id}`" in result.output, result.output
    assert "rerunning" not in result.output
