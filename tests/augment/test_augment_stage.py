"""The augmentation stage over a real catalog (the tiny world): presets, names, inherited fields, the cache, the
gate's retries and rejections, export, and the guard that keeps test frames out of training."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pytest

from clap.augment.classical import ClassicalEditor
from clap.augment.export import MANIFEST, export_augmented
from clap.augment.presets import draw_preset
from clap.augment.settings import EDITED_CAMERAS, AugmentSettings
from clap.augment.sources import edit_sources, roadblocks_with_labels
from clap.augment.stage import augment_frames, edit_root
from clap.augment.store import TABLE, commit_rows, current_rows, stage_rows
from clap.catalog import Catalog, Lineage
from clap.errors import ClapError
from clap.partition.frames import assert_no_test_frames, load_frames
from clap.partition.oracle import write_oracle_partition
from clap.planner.data import AUGMENTED_ROOT, CameraSizes, ImageView, load_split
from clap.sim.catalog import ingest_world
from tests.fakes.editor import FakeEditor, ShiftingEditor

CAMERAS = CameraSizes((64, 128), (32, 64))


@pytest.fixture(scope="module")
def world_catalog(tiny_world, tmp_path_factory):
    cat = ingest_world(tiny_world, Catalog(tmp_path_factory.mktemp("augment-catalog")), "tests")
    write_oracle_partition(cat, tiny_world / "oracle" / "labels.parquet", "tests")
    return cat


@pytest.fixture(scope="module")
def roadblock(world_catalog) -> str:
    return roadblocks_with_labels(world_catalog, "oracle", "trainval")[0]


N_FRAMES = 6  # of the roadblock's drive, spread over it: the mechanics, not the volume, are under test


def _sources(cat: Catalog, split: str, roadblocks, labels="oracle"):
    df = edit_sources(cat, split, roadblocks, labels)
    return df.iloc[:: max(1, len(df) // N_FRAMES)].head(N_FRAMES).reset_index(drop=True)


def _run(cat: Catalog, editor, settings=AugmentSettings(), split="trainval", roadblocks=None, labels="oracle"):
    rows, counts = augment_frames(cat.root, _sources(cat, split, roadblocks, labels), editor, settings,
                                  current_rows(cat, editor.name))
    version, written = commit_rows(cat, [stage_rows(cat, rows)], "tests", {})
    return rows, counts, version, written


def _fresh(world_catalog, tmp_path) -> Catalog:
    """A private copy of the module's catalog (tables only: the sensor files stay where they are)."""
    import shutil

    shutil.copytree(world_catalog.root, tmp_path / "cat")
    return Catalog(tmp_path / "cat")


def test_presets_are_one_per_timestamp_and_condition_and_deterministic():
    a, b = draw_preset("rain", "tok1", 0), draw_preset("rain", "tok1", 0)
    assert a == b and a.params == b.params
    assert draw_preset("rain", "tok2", 0) != a and draw_preset("rain", "tok1", 1) != a
    assert draw_preset("rain", "tok1", 0, attempt=1) != a  # a retry draws afresh
    assert set(draw_preset("dusk", "tok1", 0).params) == {"gamma", "light", "sky_warmth", "glow"}
    seeds = a.image_seeds(4)
    assert len(set(seeds)) == 4 and seeds == b.image_seeds(4)
    with pytest.raises(ClapError, match="unknown condition 'snow'"):
        draw_preset("snow", "tok1", 0)


def test_every_camera_of_a_timestamp_shares_one_preset_and_names_mirror_navsim(world_catalog, roadblock, tmp_path):
    cat = _fresh(world_catalog, tmp_path)
    editor = FakeEditor()
    rows, counts, _, _ = _run(cat, editor, roadblocks=[roadblock])
    sources = _sources(cat, "trainval", [roadblock])
    assert counts.edited == 2 * len(sources) and counts.cached == 0
    assert editor.calls == 2 * len(sources) and editor.images == 4 * editor.calls  # one call per timestamp
    by_cond = {c: [p for p in editor.log if p.condition == c] for c in ("rain", "dusk")}
    assert [p.to_json() for p in by_cond["rain"]] == [draw_preset("rain", t, 0).to_json() for t in sources.token]
    table = current_rows(cat)
    frames = cat.read_table("frames").to_pandas().set_index("token")
    samples = cat.read_table("samples").to_pandas().set_index("token")
    part = cat.read_table("partition").to_pandas()
    part = part[part.source == "oracle"].set_index("token")
    root = edit_root(editor, AugmentSettings())
    for row in table.itertuples():
        f, s = frames.loc[row.token], samples.loc[row.token]
        for field in ("log_name", "split", "scene_token", "timestamp_us", "x", "y", "heading", "vx", "vy", "ax", "ay",
                      "driving_command", "roadblock_id"):
            assert getattr(row, field) == f[field], field
        assert row.route_id == s.route_id
        assert np.array_equal(np.stack(row.history), np.stack(s.history))
        assert np.array_equal(np.stack(row.future), np.stack(s.future))
        assert row.is_challenging == part.loc[row.token].is_challenging and row.partition_source == "oracle"
        expected = part.loc[row.token].fine_label
        assert (pd.isna(row.fine_label) and pd.isna(expected)) or row.fine_label == expected
        for cam in EDITED_CAMERAS:
            original = getattr(row, f"source_{cam}")
            assert original == f[cam]
            stem = Path(original).stem
            assert getattr(row, cam) == f"{root}/trainval/{Path(original).parent}/{stem}_{row.condition}.jpg"
            edited = cv2.imread(str(Path(cat.root) / AUGMENTED_ROOT / getattr(row, cam)))
            source = cv2.imread(str(Path(f.sensor_root) / original))
            assert edited.shape == source.shape
        assert row.status == "kept" and row.gate_reason == "" and row.corner_shift_px <= 4.0
    # a single preset per row, the four cameras' edits written from it
    assert table.groupby(["token", "condition"]).preset_json.nunique().max() == 1


def test_a_rerun_edits_nothing_and_commits_nothing(world_catalog, roadblock, tmp_path):
    cat = _fresh(world_catalog, tmp_path)
    _, _, v1, written = _run(cat, FakeEditor(), roadblocks=[roadblock])
    assert written
    again = FakeEditor()
    rows, counts, v2, written = _run(cat, again, roadblocks=[roadblock])
    assert again.calls == 0 and counts.cached == len(rows) and counts.edited == 0
    assert v2 == v1 and not written
    # a deleted edit is made again, and only that one
    first = current_rows(cat).iloc[0]
    (Path(cat.root) / AUGMENTED_ROOT / first.cam_b0).unlink()
    third = FakeEditor()
    _, counts, _, _ = _run(cat, third, roadblocks=[roadblock])
    assert third.calls == 1 and counts.edited == 1


def test_a_changed_prompt_file_re_edits_only_the_editor_that_reads_it(world_catalog, roadblock, tmp_path):
    cat = _fresh(world_catalog, tmp_path)
    _run(cat, ClassicalEditor(), AugmentSettings(conditions=("rain",)), roadblocks=[roadblock])
    _run(cat, FakeEditor(instructions_digest="prompt-v1"), AugmentSettings(conditions=("rain",)), roadblocks=[roadblock])
    before = current_rows(cat)
    classical = ClassicalEditor()  # it never reads prompts/augment.yaml: a new digest changes nothing of it
    assert not classical.reads_instructions
    _, counts, _, _ = _run(cat, classical, AugmentSettings(conditions=("rain",)), roadblocks=[roadblock])
    assert counts.edited == 0
    reader = FakeEditor(instructions_digest="prompt-v2")
    _, counts, _, _ = _run(cat, reader, AugmentSettings(conditions=("rain",)), roadblocks=[roadblock])
    assert reader.calls == counts.edited == len(_sources(cat, "trainval", [roadblock]))
    after = current_rows(cat)
    keys = lambda df, e: set(df[df.editor == e].edit_key)  # noqa: E731
    assert keys(after, "classical") == keys(before, "classical")  # untouched
    assert keys(after, "fake").isdisjoint(keys(before, "fake"))
    assert set(after[after.editor == "fake"].instructions_hash) == {"prompt-v2"}
    # the old edits keep their files: the table's earlier version still points at real pixels
    old_root, new_root = set(before[before.editor == "fake"].edit_root), set(after[after.editor == "fake"].edit_root)
    assert old_root != new_root
    assert all((Path(cat.root) / AUGMENTED_ROOT / p).exists() for p in before.cam_f0)


def test_the_gate_retries_then_rejects_a_moved_scene_and_it_never_trains(world_catalog, roadblock, tmp_path):
    cat = _fresh(world_catalog, tmp_path)
    settings = AugmentSettings(conditions=("rain",), retries=1)
    editor = ShiftingEditor(shift_px=8)
    rows, counts, _, _ = _run(cat, editor, settings, roadblocks=[roadblock])
    n = len(rows)
    assert counts.rejected == n and counts.retried == n and editor.calls == 2 * n  # each tried twice
    table = current_rows(cat)
    assert set(table.status) == {"rejected"} and set(table.attempt) == {1}
    assert (table.corner_shift_px > 4.0).all() and table.gate_reason.str.contains("corner").all()
    assert table.cam_f0.str.contains("/rejected/").all()  # outside the NAVSIM mirror
    with pytest.raises(ClapError, match="no samples of split 'trainval' have rain/edited images"):
        load_split(cat, "trainval", CAMERAS, view=ImageView("rain", "edited"))
    # an editor whose retry is honest: kept at attempt 1
    cat2 = _fresh(world_catalog, tmp_path / "second")
    honest = ShiftingEditor(shift_px=8, honest_after=1, name="retrying")
    sources = _sources(cat2, "trainval", [roadblock]).iloc[:1]
    rows, counts = augment_frames(cat2.root, sources, honest, settings, current_rows(cat2, honest.name))
    assert rows[0]["status"] == "kept" and rows[0]["attempt"] == 1 and counts.retried == 1


def test_edited_trainval_frames_train_and_a_test_frame_never_does(world_catalog, roadblock, tmp_path, monkeypatch):
    cat = _fresh(world_catalog, tmp_path)
    _run(cat, FakeEditor(), AugmentSettings(conditions=("rain",)), roadblocks=[roadblock])
    _run(cat, FakeEditor(), AugmentSettings(conditions=("rain",)), split="test", roadblocks=[roadblock])
    pv = cat.version("partition")
    clear = load_frames(cat, CAMERAS, pv, [roadblock], "train", "test")
    rain = load_frames(cat, CAMERAS, pv, [roadblock], "train", "test", view=ImageView("rain", "edited"))
    assert 0 < len(rain) <= N_FRAMES and set(rain.data.tokens) <= set(clear.data.tokens)
    at = [clear.data.tokens.index(t) for t in rain.data.tokens]
    assert (rain.challenging == clear.challenging[at]).all()  # the labels are the originals'
    assert not torch_equal(rain.data.front, clear.data.front[at])  # the edited pixels, not the originals
    # test frames evaluate in the edited view, and the guard refuses them for training however they are named
    held = load_frames(cat, CAMERAS, pv, [roadblock], "eval", "test", view=ImageView("rain", "edited"))
    with pytest.raises(ClapError, match="test frames, edited or not, are used only for evaluation"):
        assert_no_test_frames(cat, clear.data.tokens + held.data.tokens[:1], "job x")
    # a tampered table that calls an edited test frame a trainval one: the frame still never trains
    from clap.jobs import run as job_run
    from clap.methods.registry import method
    from clap.methods.settings import ClapSettings

    table = current_rows(cat)
    test_token = table[table.split == "test"].token.iloc[0]
    forged = table.copy()
    forged.loc[forged.token == test_token, "split"] = "trainval"
    cat.write_table(TABLE, pa.Table.from_pandas(forged, preserve_index=False),
                    Lineage(producer="tests", code_version="tests", config_hash="forged"))
    job = job_run.PromptJob(roadblock, "clap_aug", 0, "test")
    settings = dataclasses.replace(method("clap_aug").settings(ClapSettings()), train_conditions=("rain",))
    frames = job_run.training_frames(cat, CAMERAS, job, settings, pv, None, [roadblock])
    assert test_token not in frames.data.tokens and len(frames) == len(clear) + len(rain)
    # and should any reader ever hand a test frame to training, the job refuses it before training
    leaky = lambda *a, **k: held  # noqa: E731
    monkeypatch.setattr(job_run, "load_frames", leaky)
    with pytest.raises(ClapError, match="used only for evaluation"):
        job_run.training_frames(cat, CAMERAS, job, settings, pv, None, [roadblock])


def torch_equal(a, b) -> bool:
    return bool((a == b).all())


def test_export_is_a_navsim_folder_that_ingests_back_to_the_same_samples(world_catalog, tiny_world, roadblock,
                                                                       tmp_path):
    cat = _fresh(world_catalog, tmp_path)
    _run(cat, FakeEditor(), AugmentSettings(conditions=("rain",)), roadblocks=[roadblock])
    summary = export_augmented(cat, "rain", "trainval", tmp_path / "export", editor="fake", show_progress=False)
    manifest = json.loads((tmp_path / "export" / MANIFEST).read_text())
    rows = current_rows(cat)
    assert summary.edited == len(rows) == manifest["counts"]["edited"]
    assert summary.frames == summary.edited + summary.rejected + summary.not_edited
    edited = {f["token"] for f in manifest["frames"] if f["status"] == "edited"}
    assert edited == set(rows.token)
    # the edited image stands at the original's name
    r = rows.iloc[0]
    exported = (tmp_path / "export" / "sensor_blobs" / "trainval" / r.source_cam_f0).read_bytes()
    assert exported == (Path(cat.root) / AUGMENTED_ROOT / r.cam_f0).read_bytes()
    # ingested back (only the exported logs, trainval only): the same samples, token for token
    import shutil

    shutil.copytree(tiny_world / "maps", tmp_path / "export" / "maps")
    back = Catalog(tmp_path / "back")
    from clap.navsim.staging import commit_ingest, ingest_config_hash, stage_log
    from clap.navsim.discover import discover_logs
    from clap.navsim.roadblocks import make_strategy
    from clap.navsim.settings import IngestSettings

    geofence = str(tmp_path / "export" / "maps" / "roadblocks.geojson")
    settings = IngestSettings(split="trainval", strategy="geofence", geofence=geofence)
    strategy = make_strategy("geofence", geofence)
    staged = [stage_log(back, ref, settings, strategy) for ref in discover_logs(tmp_path / "export", "trainval")]
    commit_ingest(back, staged, settings, ingest_config_hash(settings, strategy), "tests", str(tmp_path / "export"))
    ours = back.read_table("samples").to_pandas().sort_values("token").reset_index(drop=True)
    theirs = cat.read_table("samples").to_pandas()
    theirs = theirs[theirs.log_name.isin(set(rows.log_name)) & (theirs.split == "trainval")]
    theirs = theirs.sort_values("token").reset_index(drop=True)
    assert list(ours.token) == list(theirs.token)
    for col in ("roadblock_id", "route_id", "timestamp_us"):
        assert list(ours[col]) == list(theirs[col])
    assert all(np.array_equal(np.stack(a), np.stack(b)) for a, b in zip(ours.future, theirs.future))
    with pytest.raises(ClapError, match="already holds NAVSIM logs"):
        export_augmented(cat, "rain", "trainval", tmp_path / "export", editor="fake")
