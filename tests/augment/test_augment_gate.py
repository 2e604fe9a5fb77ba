"""The geometry gate on the synthetic world's renders at 128x72 (corners tracked) and 1920x1080 (ORB matched): it keeps
the identity and a change of brightness, rejects shifts, zooms, turns, perspective warps, pasted objects and erased
tiles, and reports its motion in source pixels."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from clap.augment.classical import ClassicalEditor
from clap.augment.geometry_gate import (
    GateScores,
    GeometryGateSettings,
    check_against,
    check_geometry,
    reference,
    source_tile_edges,
)
from clap.augment.presets import draw_preset
from clap.errors import ClapError
from clap.sim.presets import preset
from clap.sim.render import rig
from clap.sim.world import _world, frame_cameras, plan_logs

SEED = 3
FRAME = (74, 15)  # (log, frame) of the demo world: buildings both sides, lane lines, the road ahead and behind
CAMERAS = ("CAM_F0", "CAM_L0")  # a view along the road and one across it


def world_cameras(width: int, height: int, log: int, frame: int) -> dict[str, np.ndarray]:
    """The rendered cameras of one frame of the demo world, as the world writes them (JPEG), decoded to BGR."""
    world_preset = preset("demo", width, height)
    return frame_cameras(world_preset, SEED, plan_logs(world_preset, SEED, _world(world_preset, SEED))[log], frame)

# the synthetic world's sizes in the edit loop; NAVSIM's own 1920x1080 (seconds a file) in make test
@pytest.fixture(scope="module", params=["64x36", "128x72", pytest.param("1920x1080", marks=pytest.mark.slow)])
def images(request) -> list[np.ndarray]:
    width, height = map(int, request.param.split("x"))
    cameras = world_cameras(width, height, *FRAME)
    return [cameras[c] for c in CAMERAS]


# --- edits that move the picture (all keep the size; borders are filled by replicating the edge) -------------------

def _affine(image: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    return cv2.warpAffine(image, matrix, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def shifted(image: np.ndarray, dx: float) -> np.ndarray:
    return _affine(image, np.float32([[1, 0, dx], [0, 1, 0]]))


def zoomed(image: np.ndarray, factor: float) -> np.ndarray:
    h, w = image.shape[:2]
    return _affine(image, cv2.getRotationMatrix2D((w / 2, h / 2), 0.0, factor))


def rotated(image: np.ndarray, degrees: float) -> np.ndarray:
    h, w = image.shape[:2]
    return _affine(image, cv2.getRotationMatrix2D((w / 2, h / 2), degrees, 1.0))


def turned(image: np.ndarray, yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """The view of the same camera turned by (yaw, pitch): the homography K R K^-1 with the rig's own intrinsics."""
    h, w = image.shape[:2]
    K = rig(("CAM_F0",), w, h)[0].K
    y, p = np.radians(yaw_deg), np.radians(pitch_deg)
    yaw = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    pitch = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    return cv2.warpPerspective(image, K @ yaw @ pitch @ np.linalg.inv(K), (w, h), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)


def keystoned(image: np.ndarray, frac: float) -> np.ndarray:
    """The top edge pulled in by ``frac`` of the width on each side, the bottom edge kept."""
    h, w = image.shape[:2]
    corners = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    moved = np.float32([[frac * w, 0], [w - frac * w, 0], [w, h], [0, h]])
    return cv2.warpPerspective(image, cv2.getPerspectiveTransform(corners, moved), (w, h),
                               borderMode=cv2.BORDER_REPLICATE)


# --- edits that change content -------------------------------------------------------------------------------------

def _around_richest_tile(image: np.ndarray) -> tuple[slice, slice]:
    """Rows and columns of a region one and a half tiles wide centred on the tile the gate finds most edges in, so
    the region covers that whole tile and its own border lies outside it."""
    h, w = image.shape[:2]
    counts = source_tile_edges(image)
    rows, cols = counts.shape
    ty, tx = np.unravel_index(int(counts.argmax()), counts.shape)
    cy, cx, hh, hw = (ty + 0.5) * h / rows, (tx + 0.5) * w / cols, 0.75 * h / rows, 0.75 * w / cols
    return slice(int(max(0, cy - hh)), int(min(h, cy + hh))), slice(int(max(0, cx - hw)), int(min(w, cx + hw)))


def blanked(image: np.ndarray) -> np.ndarray:
    """The region around the busiest tile filled with its mean colour: content erased."""
    out = image.copy()
    region = _around_richest_tile(image)
    out[region] = np.array(cv2.mean(image[region])[:3]).round().astype(np.uint8)
    return out


def pasted(image: np.ndarray) -> np.ndarray:
    """A red box (a van the edit invented) over the busiest tile."""
    out = image.copy()
    rows, cols = _around_richest_tile(image)
    cv2.rectangle(out, (cols.start, rows.start), (cols.stop - 1, rows.stop - 1), (40, 40, 170), -1)
    return out


def _scores(images, edit) -> list[GateScores]:
    return [check_geometry(image, edit(image)) for image in images]


def test_the_identity_and_a_brightness_change_pass(images):
    for edit in (lambda x: x.copy(), lambda x: cv2.convertScaleAbs(x, alpha=0.8), lambda x: cv2.add(x, 20)):
        for scores in _scores(images, edit):
            assert scores.passed, scores.reason
            assert scores.reason == ""
            assert scores.min_tile_edge_recall > 0.9
            assert scores.n_inliers >= GeometryGateSettings().min_matches


@pytest.mark.parametrize("name, edit", [
    ("shifted 8 px", lambda x: shifted(x, 8.0)),
    ("zoomed 3%", lambda x: zoomed(x, 1.03)),
    ("rotated 2 degrees", lambda x: rotated(x, 2.0)),
    ("camera turned 1 degree right and 1 down", lambda x: turned(x, 1.0, 1.0)),
])
def test_moving_the_picture_fails(name, edit, images):
    for scores in _scores(images, edit):
        assert not scores.passed, name
        assert scores.reason


def test_a_keystone_warp_fails(images):
    """The top corners pulled in: by 4% of the width on the camera (77 px), by 6% on a render (8 px at 128x72). The
    similarity fit absorbs part of a keystone, and on a 128x72 render a 2-4% one (3-5 px) can stay inside the
    1.5 px limit once absorbed, so a render is held to the larger warp."""
    frac = 0.04 if images[0].shape[1] >= 1920 else 0.06
    for scores in _scores(images, lambda x: keystoned(x, frac)):
        assert not scores.passed


def test_motion_is_reported_in_source_pixels(images):
    """Shifts of 2 px and 8 px (on a render, 6% of its width: 8 px at 128x72) read as such at every size, though the
    fit runs on a resized working image. A render is upscaled twice and its corners tracked, which reads a shift to
    a tenth of a pixel, and the tracker's pyramid follows the larger one; 1920x1080 is halved (a working pixel is two
    source pixels) and matched by ORB, good to one pixel."""
    width = images[0].shape[1]
    camera = width >= 1920
    for dx in (2.0, 8.0 if camera else float(round(0.06 * width))):
        for scores in _scores(images, lambda x, dx=dx: shifted(x, dx)):
            assert scores.corner_shift_px == pytest.approx(dx, abs=1.0 if camera else 0.1)


@pytest.mark.parametrize("name, edit", [("blanked", blanked), ("pasted", pasted)])
def test_erased_or_invented_content_fails_on_edge_recall(name, edit, images):
    for scores in _scores(images, edit):
        assert not scores.passed, name
        assert scores.min_tile_edge_recall < GeometryGateSettings().min_tile_edge_recall
        assert "tile kept" in scores.reason


def test_rain_streaks_do_not_stand_in_for_erased_edges(images):
    """Rain drawn over an erased region adds edges there; recall counts source edges only, so it still fails."""
    editor = ClassicalEditor()
    p = draw_preset("rain", "frame-0", SEED)
    for image in images:
        rained = editor.edit([blanked(image)], replace(p, params={**p.params, "intensity": 1.0}), [1])[0]
        scores = check_geometry(image, rained)
        assert not scores.passed
        assert "tile kept" in scores.reason


def test_a_featureless_edit_fails_for_too_few_matches(images):
    for image in images:
        scores = check_geometry(image, np.full_like(image, 128))
        assert not scores.passed
        assert "too few feature matches" in scores.reason


def test_one_reference_judges_every_edit_of_its_source_as_a_fresh_check_would(images):
    """The stage computes a camera's source side once for both conditions and every retry: the scores must be those
    of a check from scratch, for kept and rejected edits alike."""
    editor = ClassicalEditor()
    for image in images:
        ref = reference(image)
        edits = [editor.edit([image], draw_preset(c, "frame-0", SEED, attempt), [1])[0]
                 for c in ("rain", "dusk") for attempt in (0, 1)] + [shifted(image, 6.0), blanked(image)]
        for edited in edits:
            assert check_against(ref, edited) == check_geometry(image, edited)
        assert not check_against(ref, shifted(image, 6.0)).passed
        with pytest.raises(ValueError, match="source's size"):
            check_against(ref, image[:-2])


# Recorded scores for CAM_F0 of FRAME: (corner shift px, worst tile recall, matches, inliers). 128x72: the tracking
# gate's when it replaced ORB on renders (issue 29); the recalls are those ORB's gate gave, the edges being unchanged.
# 1920x1080: ORB's, those of commit 1f3c8c4. A shared reference must reproduce them exactly; a change of OpenCV may
# move the floats in their last digits, never the integers.
GOLDEN = {
    "128x72": {"rain": (0.05615228033142656, 0.6739130434782609, 163, 158),
               "dusk": (0.03935022704213978, 0.9130434782608695, 162, 162),
               "shift": (6.011752066933639, 0.0, 106, 99), "blank": (0.010257890355489786, 0.0, 127, 127)},
    "1920x1080": {"rain": (0.15375843312642823, 1.0, 447, 307), "dusk": (0.32953006313482797, 0.9931640625, 439, 263),
                  "shift": (6.383094265856145, 0.0, 669, 514), "blank": (0.019937820802237567, 0.0, 665, 627)},
}


@pytest.mark.parametrize("size", sorted(GOLDEN))
def test_a_shared_reference_scores_as_recorded(size):
    image = world_cameras(*map(int, size.split("x")), *FRAME)["CAM_F0"]
    editor = ClassicalEditor()
    edits = {c: editor.edit([image], draw_preset(c, "frame-0", SEED, 0), [1])[0] for c in ("rain", "dusk")}
    edits.update(shift=shifted(image, 6.0), blank=blanked(image))
    ref = reference(image)
    for name, (shift, recall, matches, inliers) in GOLDEN[size].items():
        got = check_against(ref, edits[name])
        assert (got.n_matches, got.n_inliers) == (matches, inliers), name
        assert got.corner_shift_px == pytest.approx(shift, rel=1e-6) and got.min_tile_edge_recall == pytest.approx(
            recall, rel=1e-6), name


def test_bad_input_and_bad_settings_are_refused(images):
    with pytest.raises(ValueError, match="source's size"):
        check_geometry(images[0], images[0][:-2])
    with pytest.raises(ValueError, match="BGR uint8"):
        check_geometry(images[0].astype(np.float32), images[0].astype(np.float32))
    with pytest.raises(ClapError, match="min_tile_edge_recall"):
        GeometryGateSettings(min_tile_edge_recall=1.5)
    with pytest.raises(ClapError, match="tiles"):
        GeometryGateSettings(tiles=(0, 4))
    with pytest.raises(ClapError, match="track_window_px"):
        GeometryGateSettings(track_window_px=20)


def test_the_corner_limit_is_the_smaller_of_pixels_and_a_share_of_the_diagonal():
    settings = GeometryGateSettings()
    assert settings.corner_limit(1920, 1080) == settings.max_corner_shift_px
    assert settings.corner_limit(128, 72) == pytest.approx(settings.max_corner_shift_frac * np.hypot(128, 72))
