"""The classical rain and dusk editor: deterministic per (preset, seed), size-preserving, measurably rainy and dusky,
and kept by the geometry gate on the synthetic world's own renders at 128x72 and 1920x1080."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from clap.augment.classical import ALGORITHM_VERSION, ClassicalEditor, ClassicalSettings
from clap.augment.editor import ImageEditor
from clap.augment.geometry_gate import GeometryGateSettings, check_geometry
from clap.augment.presets import draw_preset
from clap.errors import ClapError
from clap.sim.presets import preset
from clap.sim.world import RENDERED, _world, frame_cameras, plan_logs

SEED = 3
FRAME = (74, 15)  # (log, frame) of the demo world: buildings both sides, lane lines, the road ahead and behind
TOKENS = [f"frame-{k}" for k in range(10)]  # ten timestamps, so ten presets per condition


def world_cameras(width: int, height: int, log: int, frame: int) -> list[np.ndarray]:
    """The four rendered cameras of one frame of the demo world, as the world writes them (JPEG), decoded to BGR."""
    world_preset = preset("demo", width, height)
    cameras = frame_cameras(world_preset, SEED, plan_logs(world_preset, SEED, _world(world_preset, SEED))[log], frame)
    return [cameras[c] for c in RENDERED]

@pytest.fixture(scope="module")
def small() -> list[np.ndarray]:
    return world_cameras(128, 72, *FRAME)


@pytest.fixture(scope="module")
def full() -> list[np.ndarray]:
    return world_cameras(1920, 1080, *FRAME)


def _edit(editor, images, condition, token, seed_offset=0):
    p = draw_preset(condition, token, SEED)
    return editor.edit(images, p, [s + seed_offset for s in p.image_seeds(len(images))])


def test_the_editor_is_an_image_editor_and_names_its_algorithm():
    editor = ClassicalEditor()
    assert isinstance(editor, ImageEditor)
    assert (editor.name, editor.model, editor.reads_instructions) == ("classical", f"opencv-{ALGORITHM_VERSION}", False)
    assert editor.fingerprint() == ClassicalEditor(ClassicalSettings()).fingerprint()
    assert editor.fingerprint() != ClassicalEditor(ClassicalSettings(horizon_frac=0.45)).fingerprint()


def test_bad_input_is_refused_with_a_clear_error(small):
    editor = ClassicalEditor()
    p = draw_preset("rain", "t", SEED)
    with pytest.raises(ValueError, match="one seed per image"):
        editor.edit(small, p, [1])
    with pytest.raises(ValueError, match="BGR uint8"):
        editor.edit([small[0].astype(np.float32)], p, [1])
    with pytest.raises(ClapError, match="horizon_frac"):
        ClassicalSettings(horizon_frac=1.2)


@pytest.mark.parametrize("condition", ["rain", "dusk"])
def test_edits_keep_each_image_size_and_type(condition, small, full):
    images = [small[0], full[0], small[1][:40, :100].copy()]  # sizes may differ within a call
    out = _edit(ClassicalEditor(), images, condition, "t")
    assert [(o.shape, o.dtype) for o in out] == [(i.shape, i.dtype) for i in images]


def test_the_same_preset_and_seeds_give_the_same_bytes(small):
    editor = ClassicalEditor()
    for condition in ("rain", "dusk"):
        first = _edit(editor, small, condition, "t")
        again = _edit(ClassicalEditor(), small, condition, "t")
        assert all(a.tobytes() == b.tobytes() for a, b in zip(first, again))
        other_preset = _edit(editor, small, condition, "u")
        assert all(a.tobytes() != b.tobytes() for a, b in zip(first, other_preset))


def test_another_image_seed_draws_other_rain_and_changes_no_dusk(small):
    editor = ClassicalEditor()
    rain, rain_reseeded = _edit(editor, small, "rain", "t"), _edit(editor, small, "rain", "t", seed_offset=1)
    assert all(a.tobytes() != b.tobytes() for a, b in zip(rain, rain_reseeded))  # streaks fall elsewhere
    # dusk draws nothing random (the cameras of a timestamp share one sky and one light), so the seed changes nothing
    dusk, dusk_reseeded = _edit(editor, small, "dusk", "t"), _edit(editor, small, "dusk", "t", seed_offset=1)
    assert all(a.tobytes() == b.tobytes() for a, b in zip(dusk, dusk_reseeded))


def _luma(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float64)


def test_rain_darkens_the_road_below_the_horizon(full):
    """The wet road reflects less light: the lower third (road in CAM_F0 and CAM_B0) is darker on every preset,
    streaks and reflections included."""
    editor = ClassicalEditor()
    for token in TOKENS[:4]:
        for source, edited in zip(full, _edit(editor, full, "rain", token)):
            lower = slice(2 * source.shape[0] // 3, None)
            assert _luma(edited)[lower].mean() < _luma(source)[lower].mean() - 5.0


def test_dusk_darkens_the_whole_image(full, small):
    editor = ClassicalEditor()
    for images in (full, small):
        for token in TOKENS[:4]:
            for source, edited in zip(images, _edit(editor, images, "dusk", token)):
                # below the horizon only the lamps' glow adds light: the ground keeps at most the preset's light level
                assert _luma(edited).mean() < 0.75 * _luma(source).mean()
                lower = slice(source.shape[0] // 2 + 2, None)
                assert _luma(edited)[lower].mean() < 0.6 * _luma(source)[lower].mean()


def test_the_horizon_row_follows_the_setting(full):
    """Rain darkens only below the horizon: moving the horizon up darkens rows that were above it."""
    source = full[0]
    p = draw_preset("rain", "t", SEED)
    no_streaks = replace(ClassicalSettings(), streak_gain=0.0)
    centre = ClassicalEditor(no_streaks).edit([source], p, [1])[0]
    higher = ClassicalEditor(replace(no_streaks, horizon_frac=0.3)).edit([source], p, [1])[0]
    band = slice(int(0.55 * source.shape[0]), int(0.6 * source.shape[0]))  # 5-10% of the height below the centre
    assert _luma(higher)[band].mean() < _luma(centre)[band].mean() - 3.0


@pytest.mark.parametrize("size", ["small", pytest.param("full", marks=pytest.mark.slow)])  # full: 80 gate checks at 1080p
def test_the_gate_keeps_honest_rain_and_dusk_edits(size, request):
    """Ten presets per condition on the four cameras of a world frame: every edit passes the geometry gate."""
    images = request.getfixturevalue(size)
    editor, settings = ClassicalEditor(), GeometryGateSettings()
    failures, worst_recall, worst_shift = [], 1.0, 0.0
    for condition in ("rain", "dusk"):
        for token in TOKENS:
            for cam, (source, edited) in zip(RENDERED, zip(images, _edit(editor, images, condition, token))):
                scores = check_geometry(source, edited, settings)
                worst_recall = min(worst_recall, scores.min_tile_edge_recall)
                worst_shift = max(worst_shift, scores.corner_shift_px)
                if not scores.passed:
                    failures.append(f"{condition} {token} {cam}: {scores.reason}")
    assert not failures, "\n".join(failures)
    assert worst_recall >= settings.min_tile_edge_recall
    assert worst_shift <= settings.corner_limit(images[0].shape[1], images[0].shape[0])
