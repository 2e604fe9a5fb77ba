"""`clap augment --editor qwen --model-dir DIR` through Prefect and the command line, on a tiny random
QwenImageEditPipeline saved as a model folder and one roadblock of the tiny world: the rows, the names and the
geometry gate as for the classical editor; a rerun edits nothing; a changed model folder or instruction file writes
under a new edit root.

The pipeline works at 1/256 of its ~1 MP here (96x64 for these 16:9 cameras, resized back to 128x72): the editor
never assumes the working size (tests/augment/test_augment_qwen.py checks the true one), and the VAE at ~1 MP would cost
seconds per camera.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow.dataset as pads
import pytest
import torch
from shapely.geometry import MultiPoint, mapping, shape
from typer.testing import CliRunner

from clap.augment.editors import EditorSpec
from clap.augment.geometry_gate import GeometryGateSettings, check_against, reference
from clap.augment.instructions import AUGMENT_FILE
from clap.augment.presets import draw_preset
from clap.augment.qwen import QwenEditSettings, QwenImageEditor, model_digest
from clap.augment.settings import EDITED_CAMERAS, AugmentSettings
from clap.augment.store import current_rows
from clap.catalog import Catalog
from clap.hashing import file_digest
from clap.navsim.staging import commit_ingest, ingest_config_hash, stage_log
from clap.navsim.discover import discover_logs
from clap.navsim.roadblocks import make_strategy
from clap.navsim.settings import IngestSettings
from clap.partition.oracle import write_oracle_partition
from clap.sim.catalog import ingest_world
from clap.sim.world import SPLITS
from tests.fixtures.qwen_edit_models import small_working_area, tiny_edit_pipeline

pytestmark = [pytest.mark.usefixtures("prefect_harness"), pytest.mark.slow]

ROADBLOCK = "main-005-blocked_lane"
SPLIT = "trainval"
FRAMES = 2  # the roadblock's first two trainval samples: the geofence below cuts it down to them
STEPS = "1"  # the fewest the pipeline takes; true CFG stays at the model card's 4, as the command runs it
SHRINK = 256
FOLDERS = {"cam_f0": "CAM_F0", "cam_l0": "CAM_L0", "cam_r0": "CAM_R0", "cam_b0": "CAM_B0"}


def _ingest(world: Path, catalog: Catalog, geofence: Path) -> Catalog:
    for split in SPLITS:
        settings = IngestSettings(split=split, strategy="geofence", geofence=str(geofence))
        strategy = make_strategy("geofence", str(geofence))
        staged = [stage_log(catalog, ref, settings, strategy) for ref in discover_logs(world, split)]
        commit_ingest(catalog, staged, settings, ingest_config_hash(settings, strategy), "tests", str(world))
    return catalog


@pytest.fixture(scope="module")
def catalog(tiny_world, tmp_path_factory):
    """The tiny world ingested with a geofence whose ROADBLOCK holds only its first FRAMES trainval samples: the
    flow edits a whole roadblock, and each edit through the pipeline costs a second here."""
    world, tmp = tiny_world, tmp_path_factory.mktemp("flow-augment-qwen")
    full = ingest_world(world, Catalog(tmp / "full"), "tests")
    frames = full.read_table("frames", filter=pads.field("split") == SPLIT).to_pandas()
    samples = set(full.read_table("samples", filter=pads.field("split") == SPLIT, columns=["token"]).to_pandas().token)
    first = frames[frames.token.isin(samples) & (frames.roadblock_id == ROADBLOCK)].sort_values("timestamp_us")
    around = MultiPoint(list(zip(first.x[:FRAMES], first.y[:FRAMES]))).buffer(2.0)  # frames lie ~5 m apart
    doc = json.loads((world / "maps" / "roadblocks.geojson").read_text())
    (feature,) = [f for f in doc["features"] if f["properties"]["roadblock_id"] == ROADBLOCK]
    feature["geometry"] = mapping(shape(feature["geometry"]).intersection(around))
    geofence = tmp / "roadblocks.geojson"
    geofence.write_text(json.dumps(doc))
    cat = _ingest(world, Catalog(tmp / "catalog"), geofence)
    write_oracle_partition(cat, world / "oracle" / "labels.parquet", "tests")
    return cat


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("qwen") / "Qwen-Image-Edit"
    tiny_edit_pipeline(tmp_path_factory.mktemp("tokenizer"), seed=0).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module", autouse=True)
def small_and_single_threaded():
    """The pipeline at 1/SHRINK of its working area, and torch on one thread: on tensors this small, more threads
    only wait for each other, and on a busy machine for a core (8 pipeline calls took 44 s on two threads against
    6 s on one, on two shared cores)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with small_working_area(SHRINK):
            yield
    finally:
        torch.set_num_threads(threads)


def _augment(root: str, model: Path) -> str:
    from clap_cli.main import app

    result = CliRunner().invoke(app, ["augment", "--catalog", root, "--editor", "qwen", "--model-dir", str(model),
                                      "--steps", STEPS, "--conditions", "rain", "--splits", SPLIT,
                                      "--roadblocks", ROADBLOCK])
    assert result.exit_code == 0, result.output
    return " ".join(result.output.split())  # rich wraps long lines


def _counts(output: str) -> tuple[int, int, int]:
    m = re.search(r"([\d,]+) frame edits, ([\d,]+) edited, ([\d,]+) cached", output)
    assert m, output
    return tuple(int(g.replace(",", "")) for g in m.groups())


def _read(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, f"{path} does not decode"
    return img


def _check_rows(catalog: Catalog, rows, model: Path, instructions: Path = AUGMENT_FILE) -> str:
    """The rows of one run: editor, weights, prompt, names and files as the gate decided; returns the edit root."""
    base = Path(catalog.root) / "augmented"
    frames = catalog.read_table("frames").to_pandas()
    frames = frames[(frames.split == SPLIT) & (frames.roadblock_id == ROADBLOCK)].set_index("token")
    assert len(rows) == FRAMES and set(rows.token) <= set(frames.index)
    assert set(rows.editor) == {"qwen"} and set(rows.condition) == {"rain"} and set(rows.split) == {SPLIT}
    assert set(rows.model) == {model_digest(model)}  # the weights' digest, not a name
    assert set(rows.instructions_hash) == {file_digest(instructions)}
    assert rows.edit_key.is_unique and rows.editor_fingerprint.nunique() == 1
    (root,) = set(rows.edit_root)
    assert root.startswith("qwen-")
    assert set(rows.status) <= {"kept", "rejected"}
    for row in rows.itertuples(index=False):
        assert (row.gate_reason == "") == (row.status == "kept"), row.gate_reason
        if row.status == "rejected":  # the last attempt's reasons, each naming its camera
            assert re.match(r"cam_(f0|l0|r0|b0): ", row.gate_reason), row.gate_reason
        folder = root if row.status == "kept" else f"{root}/rejected"
        frame = frames.loc[row.token]
        for col, cam in FOLDERS.items():
            source = getattr(frame, col)
            assert getattr(row, f"source_{col}") == source
            stem = Path(source).stem
            assert Path(source).parent.as_posix() == f"{row.log_name}/{cam}"
            assert getattr(row, col) == f"{folder}/{SPLIT}/{row.log_name}/{cam}/{stem}_rain.jpg"
            edited = _read(base / getattr(row, col))
            original = _read(Path(frame.sensor_root) / source)
            assert edited.shape == original.shape  # the source's size, back from the pipeline's working size
            assert np.abs(edited.astype(int) - original).mean() > 1.0  # edited, not copied
            # a rejected edit is never where a reader of the NAVSIM mirror looks
            other = root if row.status == "rejected" else f"{root}/rejected"
            assert not (base / f"{other}/{SPLIT}/{row.log_name}/{cam}/{stem}_rain.jpg").exists()
    return root


def _gate_agrees(catalog: Catalog, row) -> None:
    """The recorded status is the gate's verdict on the stored pixels (far from its thresholds, JPEG aside)."""
    gate = GeometryGateSettings()
    frames = catalog.read_table("frames").to_pandas().set_index("token")
    frame = frames.loc[row.token]
    verdicts = [check_against(reference(_read(Path(frame.sensor_root) / getattr(frame, c)), gate),
                              _read(Path(catalog.root) / "augmented" / getattr(row, c)), gate) for c in EDITED_CAMERAS]
    assert all(v.passed for v in verdicts) == (row.status == "kept"), [v.reason for v in verdicts]


def test_qwen_augment_through_the_flow(catalog, model_dir, tmp_path):
    root = str(catalog.root)
    first = _augment(root, model_dir)
    assert _counts(first) == (FRAMES, FRAMES, 0), first
    rows = current_rows(catalog, "qwen").sort_values("timestamp_us").reset_index(drop=True)
    assert len(rows) == FRAMES
    edit_root = _check_rows(catalog, rows, model_dir)
    # a tiny random model's edits are noise to the gate: what the Qwen path adds here is its rejected rows, their
    # reasons and the rejected/ folder (kept edits and their names are the classical flow test's)
    assert (rows.status == "rejected").all() and (rows.attempt == 1).all()  # one retry, then recorded
    assert f"{int((rows.status == 'kept').sum())} kept and {int((rows.status == 'rejected').sum())} rejected" in first

    # the stored pixels are the editor's: the first timestamp's last attempt, edited again in this process under the
    # preset and seeds its row records, matches its files up to JPEG
    row = rows.iloc[0]
    preset = draw_preset("rain", row.token, 0, int(row.attempt))
    assert json.loads(row.preset_json) == json.loads(preset.to_json())
    editor = QwenImageEditor.from_pretrained(model_dir, device="cpu", steps=int(STEPS))
    assert editor.settings == QwenEditSettings(steps=1, true_cfg_scale=4.0)
    frames = catalog.read_table("frames").to_pandas().set_index("token")
    sources = [_read(Path(frames.loc[row.token].sensor_root) / getattr(row, f"source_{c}")) for c in EDITED_CAMERAS]
    again = editor.edit(sources, preset, preset.image_seeds(len(sources)))
    for c, image in zip(EDITED_CAMERAS, again):
        stored = _read(Path(catalog.root) / "augmented" / getattr(row, c))
        assert np.abs(stored.astype(int) - image).mean() < 2.0, c
    for r in rows.itertuples(index=False):
        _gate_agrees(catalog, r)

    # a rerun edits nothing and commits nothing
    version = catalog.version("augmented_frames")
    again_out = _augment(root, model_dir)
    assert _counts(again_out) == (FRAMES, 0, FRAMES) and "(unchanged)" in again_out, again_out
    assert catalog.version("augmented_frames") == version

    # the same weights in another folder: the same edit root, nothing edited (the path is not the weights)
    moved = tmp_path / "moved"
    shutil.copytree(model_dir, moved)
    same = _augment(root, moved)
    assert _counts(same) == (FRAMES, 0, FRAMES), same
    assert set(current_rows(catalog, "qwen").edit_root) == {edit_root}

    # other weights: a new digest, a new edit root beside the old one, every frame edited again
    other = tmp_path / "other"
    tiny_edit_pipeline(tmp_path / "tokenizer", seed=1).save_pretrained(other)
    changed = _augment(root, other)
    assert _counts(changed) == (FRAMES, FRAMES, 0), changed
    rows2 = current_rows(catalog, "qwen")
    new_root = _check_rows(catalog, rows2, other)
    assert new_root != edit_root and (Path(catalog.root) / "augmented" / edit_root).is_dir()
    assert set(rows2.edit_key).isdisjoint(rows.edit_key)
    for r in rows2.itertuples(index=False):
        _gate_agrees(catalog, r)

    # new weights saved into the same folder, in the same process: the editor is built again from them (a long-lived
    # worker must not go on editing with the weights it loaded first)
    shutil.rmtree(other)
    tiny_edit_pipeline(tmp_path / "tokenizer", seed=2).save_pretrained(other)
    replaced = _augment(root, other)
    assert _counts(replaced) == (FRAMES, FRAMES, 0), replaced
    assert _check_rows(catalog, current_rows(catalog, "qwen"), other) not in (edit_root, new_root)

    # another instruction file (no command-line option names one: through the flow with the spec's file)
    from flows.augment import augment_flow

    custom = tmp_path / "augment.yaml"
    custom.write_text(AUGMENT_FILE.read_text().replace("heavy rain", "a light drizzle"))
    spec = EditorSpec("qwen", str(model_dir), "cpu", int(STEPS), None, str(custom))
    run = augment_flow(root, spec, AugmentSettings(conditions=("rain",)), (SPLIT,), (ROADBLOCK,), "oracle",
                       show_progress=False)
    assert run.committed and run.counts.edited == FRAMES and run.counts.cached == 0
    rows3 = current_rows(catalog, "qwen")
    third_root = _check_rows(catalog, rows3, model_dir, custom)
    assert third_root not in (edit_root, new_root)
    # the instruction reached the pipeline: the same weights, seeds and sources under another prompt give other
    # pixels (a tiny random text encoder moves them little; the same pixels would encode to the same bytes)
    base = Path(catalog.root) / "augmented"
    before = rows.set_index("token")
    for r in rows3.itertuples(index=False):
        if r.attempt == before.loc[r.token].attempt:
            assert (base / r.cam_f0).read_bytes() != (base / before.loc[r.token].cam_f0).read_bytes()
