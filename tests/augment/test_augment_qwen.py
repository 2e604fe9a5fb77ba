"""QwenImageEditor through the real ``QwenImageEditPipeline`` with tiny random parts, on the CPU.

Most edits run under ``small_working_area`` (the pipeline at 1/16 MP instead of 1 MP: the VAE at full size costs
seconds per image here); one test runs the true ~1 MP working size to check the resize back from 1376x768.
"""

from __future__ import annotations

import json
import sys

import cv2
import numpy as np
import pytest
import torch

from clap.augment.editor import ImageEditor
from clap.augment.instructions import AUGMENT_FILE, load_instructions
from clap.augment.presets import draw_preset
from clap.augment.qwen import (QwenEditSettings, QwenImageEditor, check_model_dir, load_lightning_lora,
                               model_digest)
from clap.errors import ClapError
from tests.fixtures.qwen_edit_models import (RecordingPipeline, camera_images, small_working_area, tiny_edit_pipeline,
                                      to_channels_last)

STEPS = 2
RAIN = draw_preset("rain", "frame-a", seed=0)
SEEDS = [11, 12, 13, 14]
H, W = 72, 128  # a 16:9 camera; the portrait one below is 90 wide and 150 high


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    return tiny_edit_pipeline(tmp_path_factory.mktemp("tokenizer"), channels_last=True)


def editor_over(pipeline, instructions=None, **settings) -> tuple[QwenImageEditor, RecordingPipeline]:
    recorder = RecordingPipeline(pipeline)
    settings = QwenEditSettings(**{"steps": STEPS, **settings})
    return QwenImageEditor(recorder, model="tiny-random", settings=settings, instructions=instructions), recorder


def bgr_at(rgb_float: np.ndarray, height: int, width: int) -> np.ndarray:
    """What the editor must return for one pipeline output: uint8, resized to the source, channels as BGR."""
    rgb8 = np.clip(np.rint(rgb_float * 255), 0, 255).astype(np.uint8)
    shrinking = height * width < rgb8.shape[0] * rgb8.shape[1]
    rgb8 = cv2.resize(rgb8, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_CUBIC)
    return rgb8[..., ::-1]


@pytest.fixture(scope="module")
def cameras() -> list[np.ndarray]:
    """Four cameras of one timestamp; the third repeats the first, to be edited under another seed."""
    a, b, c = camera_images(3, H, W)
    return [a, b, a.copy(), c]


@pytest.fixture(scope="module")
def rain_edits(pipeline, cameras):
    """The four cameras edited twice with the same seeds, and what the pipeline was given and returned."""
    editor, recorder = editor_over(pipeline)
    with small_working_area():
        first = editor.edit(cameras, RAIN, SEEDS)
        second = editor.edit(cameras, RAIN, SEEDS)
    return first, second, recorder


@pytest.fixture(scope="module")
def second_camera_alone(pipeline, cameras):
    editor, _ = editor_over(pipeline)
    with small_working_area():
        return editor.edit(cameras[1:2], RAIN, SEEDS[1:2])[0]


def test_the_editor_implements_the_protocol(pipeline):
    editor, _ = editor_over(pipeline)
    assert isinstance(editor, ImageEditor)
    assert (editor.name, editor.model, editor.reads_instructions) == ("qwen", "tiny-random", True)


def test_the_four_cameras_go_through_one_batched_call(rain_edits, cameras):
    _, _, recorder = rain_edits
    assert [len(c["image"]) for c in recorder.calls] == [4, 4]  # one call of four images per edit()
    call = recorder.calls[0]
    instructions = load_instructions()
    assert len(call["image"]) == 4 and [im.mode for im in call["image"]] == ["RGB"] * 4
    assert call["prompt"] == [instructions.instruction("rain")] * 4
    assert call["negative_prompt"] == [instructions.negative] * 4  # true CFG at 4 needs a negative prompt
    assert (call["true_cfg_scale"], call["num_inference_steps"], call["output_type"]) == (4.0, STEPS, "np")
    assert [g.initial_seed() for g in call["generator"]] == SEEDS  # one generator per image


def test_edits_are_bgr_uint8_at_the_source_size_in_camera_order(rain_edits, cameras):
    first, _, recorder = rain_edits
    given, returned = recorder.calls[0]["image"], recorder.outputs[0]
    assert returned.shape == (4, 192, 352, 3)  # the pipeline's own working size, not the source's
    for i, (source, edit) in enumerate(zip(cameras, first)):
        np.testing.assert_array_equal(np.asarray(given[i]), source[..., ::-1], err_msg=f"camera {i} input")
        assert edit.dtype == np.uint8 and edit.shape == (H, W, 3) and edit.flags.c_contiguous
        np.testing.assert_array_equal(edit, bgr_at(returned[i], H, W), err_msg=f"camera {i} output")


def test_a_seed_decides_the_edit(rain_edits):
    first, second, _ = rain_edits
    for i in range(4):
        np.testing.assert_array_equal(first[i], second[i], err_msg=f"camera {i}: same seed, another edit")
    # cameras 0 and 2 are the same frame under seeds 11 and 13
    assert np.abs(first[0].astype(int) - first[2]).mean() > 2.0


def test_an_image_edited_alone_matches_its_edit_within_the_batch(rain_edits, second_camera_alone):
    """Each image's noise comes from its own generator, and no row of the batch reads another: alone or among
    four, camera 1 gets the same edit (up to float rounding, at most one grey level here)."""
    first, _, _ = rain_edits
    diff = np.abs(first[1].astype(int) - second_camera_alone)
    assert diff.max() <= 1 and (diff > 0).mean() < 1e-3


def test_cameras_of_two_sizes_go_in_one_call_per_size(pipeline):
    wide, tall = camera_images(2, H, W, seed=1), camera_images(2, 150, 90, seed=2)
    images = [wide[0], tall[0], wide[1], tall[1]]
    editor, recorder = editor_over(pipeline)
    with small_working_area():
        edits = editor.edit(images, RAIN, SEEDS)
    # the pipeline resizes a batch to its first image's aspect ratio, so each size is its own batch
    assert [len(c["image"]) for c in recorder.calls] == [2, 2]
    assert [g.initial_seed() for c in recorder.calls for g in c["generator"]] == [11, 13, 12, 14]
    assert [e.shape for e in edits] == [(H, W, 3), (150, 90, 3), (H, W, 3), (150, 90, 3)]
    wide_out, tall_out = recorder.outputs
    assert tall_out.shape == (2, 320, 192, 3)
    for edit, rgb in zip(edits, [wide_out[0], tall_out[0], wide_out[1], tall_out[1]]):
        np.testing.assert_array_equal(edit, bgr_at(rgb, *edit.shape[:2]))


def test_without_cfg_no_negative_prompt_is_sent_and_the_instruction_file_is_read(pipeline, tmp_path, cameras):
    custom = tmp_path / "augment.yaml"
    custom.write_text(AUGMENT_FILE.read_text().replace("heavy rain", "a light drizzle"))
    instructions = load_instructions(custom)
    editor, recorder = editor_over(pipeline, instructions=instructions, true_cfg_scale=1.0)
    with small_working_area():
        editor.edit(cameras[:1], RAIN, SEEDS[:1])
    call = recorder.calls[0]
    assert "negative_prompt" not in call and call["true_cfg_scale"] == 1.0
    assert "a light drizzle" in call["prompt"][0] and call["prompt"] == [instructions.instruction("rain")]


@pytest.mark.slow  # the tiny pipeline run at its full one-megapixel working size: seconds
def test_the_pipelines_one_megapixel_output_is_resized_back(pipeline, cameras):
    editor, recorder = editor_over(pipeline, steps=1, true_cfg_scale=1.0)
    edit = editor.edit(cameras[:1], RAIN, SEEDS[:1])[0]
    assert recorder.outputs[0].shape == (1, 768, 1376, 3)  # 16:9 at ~1 MP, as 1920x1080 would be
    assert edit.shape == (H, W, 3)
    np.testing.assert_array_equal(edit, bgr_at(recorder.outputs[0][0], H, W))


def test_bad_input_is_refused_with_a_clear_error(pipeline, cameras):
    editor, recorder = editor_over(pipeline)
    with pytest.raises(ValueError, match="4 images but 3 seeds"):
        editor.edit(cameras, RAIN, SEEDS[:3])
    with pytest.raises(ValueError, match=r"image 1: expected a BGR uint8 array \(H, W, 3\), got float32"):
        editor.edit([cameras[0], cameras[1].astype(np.float32)], RAIN, SEEDS[:2])
    with pytest.raises(ValueError, match=r"image 0: .* got uint8 \(72, 128\)"):
        editor.edit([cameras[0][..., 0]], RAIN, SEEDS[:1])
    assert editor.edit([], RAIN, []) == [] and recorder.calls == []
    with pytest.raises(ClapError, match="steps must be a positive integer"):
        QwenEditSettings(steps=0)
    with pytest.raises(ClapError, match="true_cfg_scale must be a number >= 1"):
        QwenEditSettings(true_cfg_scale=0.5)


def test_the_fingerprint_sees_model_settings_lora_and_instruction_text(pipeline, tmp_path):
    def fingerprint(model="tiny-random", settings=QwenEditSettings(), lora=None, instructions=None):
        return QwenImageEditor(pipeline, model=model, settings=settings, lora=lora,
                               instructions=instructions).fingerprint()

    same_text = tmp_path / "same.yaml"
    same_text.write_text(AUGMENT_FILE.read_text())
    changed = tmp_path / "changed.yaml"
    changed.write_text(AUGMENT_FILE.read_text().replace("thick grey overcast sky", "low dark clouds"))
    base = fingerprint()
    assert fingerprint() == base
    assert fingerprint(instructions=load_instructions(same_text)) == base  # the bytes count, not the path
    others = [fingerprint(model="other-weights"), fingerprint(settings=QwenEditSettings(steps=8)),
              fingerprint(settings=QwenEditSettings(true_cfg_scale=1.0)), fingerprint(lora="lora-digest"),
              fingerprint(instructions=load_instructions(changed))]
    assert len({base, *others}) == 6
    # the digest recorded beside every edit (augmented_frames.instructions_hash) is the instruction file's
    assert QwenImageEditor(pipeline, model="m", instructions=load_instructions(changed)).instructions_digest == \
        load_instructions(changed).digest != load_instructions().digest


def test_a_saved_pipeline_loads_with_from_pretrained(pipeline, tmp_path, second_camera_alone, cameras):
    folder = tmp_path / "qwen-image-edit"
    pipeline.save_pretrained(folder)
    assert check_model_dir(folder)["_class_name"] == "QwenImageEditPipeline"
    editor = QwenImageEditor.from_pretrained(folder, device="cpu", steps=STEPS)
    assert editor.model == model_digest(folder) and editor.settings == QwenEditSettings(steps=STEPS)
    assert editor.pipeline.transformer.dtype == editor.pipeline.text_encoder.dtype == torch.float32  # on the CPU
    to_channels_last(editor.pipeline.vae)  # it loads channels-first; as the module's pipeline, the same kernels run
    with small_working_area():
        edit = editor.edit(cameras[1:2], RAIN, SEEDS[1:2])[0]
    np.testing.assert_array_equal(edit, second_camera_alone)


def test_the_model_digest_sees_configs_and_weight_bytes(pipeline, tmp_path):
    folder = tmp_path / "qwen-image-edit"
    pipeline.save_pretrained(folder)
    digest = model_digest(folder)
    assert model_digest(folder) == digest
    config = folder / "scheduler" / "scheduler_config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "shift": 2.0}))
    after_config = model_digest(folder)
    assert after_config != digest
    weights = next((folder / "vae").glob("*.safetensors"))
    data = bytearray(weights.read_bytes())
    data[-1] ^= 1  # the last byte of the last tensor: in the sampled tail
    weights.write_bytes(bytes(data))
    assert model_digest(folder) not in (digest, after_config)


def test_a_folder_that_is_not_a_qwen_edit_pipeline_is_refused(tmp_path):
    with pytest.raises(ClapError, match="does not exist"):
        QwenImageEditor.from_pretrained(tmp_path / "nowhere", device="cpu")
    with pytest.raises(ClapError, match=r"not a diffusers pipeline folder: it has no model_index.json"):
        QwenImageEditor.from_pretrained(tmp_path, device="cpu")
    (tmp_path / "model_index.json").write_text(json.dumps({"_class_name": "QwenImageEditPlusPipeline"}))
    with pytest.raises(ClapError, match="holds a 'QwenImageEditPlusPipeline'.*refuses batches"):
        check_model_dir(tmp_path)
    (tmp_path / "model_index.json").write_text(json.dumps({"_class_name": "QwenImageEditPipeline"}))
    (tmp_path / "vae").mkdir()
    (tmp_path / "vae" / "config.json").write_text("{}")
    with pytest.raises(ClapError, match=r"missing scheduler/, vae/ weights \(\*\.safetensors or .*\), transformer/"):
        check_model_dir(tmp_path)


def test_a_lora_needs_a_safetensors_file_and_peft(pipeline, tmp_path, monkeypatch):
    with pytest.raises(ClapError, match="expected an existing .safetensors file"):
        load_lightning_lora(pipeline, tmp_path / "missing.safetensors")
    lora = tmp_path / "lightning.safetensors"
    lora.write_bytes(b"")
    monkeypatch.setitem(sys.modules, "peft", None)  # as where peft is not installed: import raises ImportError
    with pytest.raises(ClapError, match="needs the peft package"):
        load_lightning_lora(pipeline, lora)
