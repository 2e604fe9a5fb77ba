"""The world's own rain and dusk: same geometry as the clear day, deterministic, named beside the originals,
written once."""

from __future__ import annotations

import dataclasses
import json
import pickle
import shutil

import cv2
import numpy as np
import pytest

from clap.errors import ClapError
from clap.navsim import CAMERAS
from clap.sim import weather_marker
from clap.sim.atmosphere import LOOKS, lamp_faces
from clap.sim.render import box_quads, render, rig
from clap.sim.weather import render_weather
from clap.sim.world import RENDERED, _world, generate_log, plan_logs, weather_path
from tests.fixtures.tiny_world import TINY  # the tiny_world fixture's preset



@pytest.fixture(scope="module")
def wet_world(tiny_world, tmp_path_factory):
    """A copy of the tiny world with its world.json (as clap world generate writes it) and the test split's
    weather rendered; the first call's summary rides along."""
    root = tmp_path_factory.mktemp("wet") / "world"
    shutil.copytree(tiny_world / "navsim_logs", root / "navsim_logs")
    shutil.copytree(tiny_world / "sensor_blobs" / "test", root / "sensor_blobs" / "test",
                    ignore=shutil.ignore_patterns("MergedPointCloud"))
    (root / "world.json").write_text(json.dumps({"preset": dataclasses.asdict(TINY), "seed": 3}))
    summary = render_weather(root, splits=("test",), workers=2, show_progress=False)
    return root, summary


def _frames(root, split="test"):
    for pkl in sorted((root / "navsim_logs" / split).glob("*.pkl")):
        yield from pickle.loads(pkl.read_bytes())


def test_every_camera_of_every_frame_has_each_condition_beside_its_image(wet_world):
    root, summary = wet_world
    frames = list(_frames(root))
    assert summary.frames == {"rain/test": len(frames), "dusk/test": len(frames)}
    assert summary.written == 2 * len(frames) * len(CAMERAS) and summary.current == ()
    for frame in frames[::7]:
        for cam in CAMERAS:
            path = frame["cams"][cam]["data_path"]
            for condition in ("rain", "dusk"):
                # <log>/<CAM>/<token>_<condition>.jpg: the name clap.planner.data's ImageView reads
                assert weather_path(path, condition) == path.removesuffix(".jpg") + f"_{condition}.jpg"
                assert (root / "sensor_blobs" / "test" / weather_path(path, condition)).exists()
    assert not list((root / "sensor_blobs" / "trainval").rglob("*_rain.jpg"))  # only the splits asked for


def test_the_weather_images_differ_from_the_clear_day_and_darken_at_dusk(wet_world):
    root, _ = wet_world
    frame = list(_frames(root))[20]
    base = root / "sensor_blobs" / "test"
    for cam in RENDERED:
        path = frame["cams"][cam]["data_path"]
        clear = cv2.imread(str(base / path)).astype(float)
        rain = cv2.imread(str(base / weather_path(path, "rain"))).astype(float)
        dusk = cv2.imread(str(base / weather_path(path, "dusk"))).astype(float)
        assert np.abs(rain - clear).mean() > 10 and np.abs(dusk - clear).mean() > 10
        assert dusk.mean() < 0.6 * clear.mean()
        assert rain.std() < clear.std()  # fog and a wet road lower the contrast


def test_a_rerun_writes_nothing_and_a_stale_or_interrupted_one_redraws_what_it_must(wet_world):
    root, _ = wet_world
    files = sorted((root / "sensor_blobs" / "test").rglob("*_rain.jpg"))
    stamps = {p: p.stat().st_mtime_ns for p in files}
    again = render_weather(root, splits=("test",), workers=1, show_progress=False)
    assert again.written == 0 and set(again.current) == {"rain/test", "dusk/test"}
    assert {p: p.stat().st_mtime_ns for p in files} == stamps
    # a run cut short: two files gone, the pair only started -> exactly those two are drawn again, identically
    lost = files[:2]
    before = [p.read_bytes() for p in lost]
    for p in lost:
        p.unlink()
    marker = json.loads((root / weather_marker.MARKER).read_text())
    marker["pairs"]["rain/test"] = weather_marker.STARTED
    (root / weather_marker.MARKER).write_text(json.dumps(marker))
    resumed = render_weather(root, conditions=("rain",), splits=("test",), workers=1, show_progress=False)
    assert resumed.written == 2 and [p.read_bytes() for p in lost] == before
    # images another code version drew are never trusted: everything of the pair is drawn again
    current = (root / weather_marker.MARKER).read_text()
    marker = json.loads(current)
    marker["code"] = "0.0.0+another"
    (root / weather_marker.MARKER).write_text(json.dumps(marker))
    redone = render_weather(root, conditions=("dusk",), splits=("test",), workers=2, show_progress=False)
    assert redone.written == redone.frames["dusk/test"] * len(CAMERAS)
    assert set(json.loads((root / weather_marker.MARKER).read_text())["pairs"]) == {"dusk/test"}
    (root / weather_marker.MARKER).write_text(current)  # the rain images are this code's: leave the world current


def test_a_world_the_seed_does_not_simulate_is_refused(wet_world, tmp_path):
    root, _ = wet_world
    other = tmp_path / "other"
    shutil.copytree(root / "navsim_logs", other / "navsim_logs")
    (other / "world.json").write_text(json.dumps({"preset": dataclasses.asdict(TINY), "seed": 4}))
    with pytest.raises(ClapError, match="world.json|seed 4"):
        render_weather(other, splits=("test",), workers=1, show_progress=False)
    with pytest.raises(ClapError, match="no world.json"):
        render_weather(tmp_path / "nothing", workers=1, show_progress=False)
    with pytest.raises(ClapError, match="unknown weather condition 'snow'"):
        render_weather(root, conditions=("snow",), workers=1, show_progress=False)


def test_generating_a_log_with_weather_writes_the_same_images_as_rendering_them_later(wet_world, tmp_path):
    root, _ = wet_world
    plan = next(p for p in plan_logs(TINY, 3, _world(TINY, 3)) if p.split == "test")
    generate_log(TINY, 3, plan, str(tmp_path), ("rain", "dusk"))
    for rel in sorted((tmp_path / "sensor_blobs" / "test").rglob("*_*.jpg"))[::5]:
        assert rel.read_bytes() == (root / rel.relative_to(tmp_path)).read_bytes()  # one seed per frame and camera
    clear = sorted(p for p in (tmp_path / "sensor_blobs").rglob("*.jpg") if "_" not in p.stem)
    assert clear and all(p.read_bytes() == (root / p.relative_to(tmp_path)).read_bytes() for p in clear[::9])


def _footprint(img: np.ndarray, empty: np.ndarray) -> np.ndarray:
    """The pixels a box touches: those that change when it is drawn (its anti-aliased rim included)."""
    return np.abs(img.astype(int) - empty.astype(int)).sum(axis=-1) > 0


@pytest.mark.parametrize("condition", ["rain", "dusk"])
def test_the_weather_moves_nothing(condition):
    """A box lands on the same pixels under every condition: a look recolours quads, it never moves them."""
    camera = next(c for c in rig(CAMERAS, 128, 72) if c.name == "CAM_F0")
    pose = np.array([10.0, 5.0, 0.3])
    ahead = np.array([np.cos(pose[2]), np.sin(pose[2])])
    centre = pose[:2] + 12.0 * ahead
    box = box_quads(centre[0], centre[1], pose[2], 1.5, 2.0, 1.5)
    grass, sky = (70, 125, 80), (235, 200, 150)
    none = (np.zeros((0, 4, 3)), np.zeros((0, 3)))
    solids = (box, np.full((5, 3), 250.0))
    # what falls between scene and lens is drawn from the generator: off here, so only the scene's own light shows
    quiet = dataclasses.replace(LOOKS[condition], streaks=0.0, drops=0, noise=0.0)

    def draw(look, with_box):
        return render(camera, pose, none, solids if with_box else none, sky, grass, look=look,
                      rng=None if look is None else np.random.default_rng(0))

    clear = _footprint(draw(None, True), draw(None, False))
    wet = _footprint(draw(quiet, True), draw(quiet, False))
    assert clear.sum() > 50
    assert (clear & wet).sum() / (clear | wet).sum() > 0.98  # only rim pixels of faint coverage may round away
    ys, xs = np.nonzero(clear)
    yw, xw = np.nonzero(wet)
    assert abs(xs.mean() - xw.mean()) < 0.25 and abs(ys.mean() - yw.mean()) < 0.25


def test_rain_is_drawn_from_the_frame_and_camera_seed():
    camera = next(c for c in rig(CAMERAS, 128, 72) if c.name == "CAM_F0")
    args = (camera, np.zeros(3), (np.zeros((0, 4, 3)), np.zeros((0, 3))), (np.zeros((0, 4, 3)), np.zeros((0, 3))),
            (0, 0, 0), (70, 125, 80))
    a = render(*args, look=LOOKS["rain"], rng=np.random.default_rng([3, 1]))
    b = render(*args, look=LOOKS["rain"], rng=np.random.default_rng([3, 1]))
    c = render(*args, look=LOOKS["rain"], rng=np.random.default_rng([3, 2]))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    with pytest.raises(ValueError, match="seeded generator"):
        render(*args, look=LOOKS["rain"])


def test_lamps_tile_the_front_and_rear_faces_exactly():
    box = box_quads(3.0, -2.0, 0.4, 4.5, 1.9, 1.5)
    quads, colours, kinds = lamp_faces(box, (150, 90, 40))
    area = lambda q: np.linalg.norm(np.cross(q[1] - q[0], q[3] - q[0]))  # noqa: E731  (rectangles)
    assert np.isclose(sum(area(q) for q in quads), sum(area(q) for q in box))
    assert (kinds == 1).sum() == 2 and (kinds == 2).sum() == 2  # two headlamps, two tail lamps
    front, rear = box[0], box[2]
    for kind, face in ((1, front), (2, rear)):
        n = np.cross(face[1] - face[0], face[3] - face[0])
        for q in quads[kinds == kind]:
            assert np.allclose((q - face[0]) @ n, 0.0)  # in the face's plane
    assert np.allclose(colours, (150, 90, 40))


def test_the_command_line_reports_a_current_world_in_one_line(wet_world):
    from typer.testing import CliRunner

    from clap_cli.main import app

    root, _ = wet_world
    result = CliRunner().invoke(app, ["world", "render-weather", "--world", str(root), "--splits", "test"])
    assert result.exit_code == 0, result.output
    line = " ".join(result.output.split())
    assert "0 images written" in line and "already current: rain/test, dusk/test" in line
    bad = CliRunner().invoke(app, ["world", "render-weather", "--world", str(root), "--conditions", "fog"])
    assert bad.exit_code == 1 and "--conditions 'fog': expected some of rain, dusk" in bad.output
