"""Ingestion of the NAVSIM sample through the library path: tables, idempotent commits."""

from __future__ import annotations

import copy
import math
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from clap.catalog import Catalog
from clap.navsim import CAMERAS
from clap.navsim.staging import commit_ingest, ingest_config_hash, stage_log
from clap.navsim.discover import discover_logs
from clap.navsim.ingest import ingest_log
from clap.navsim.roadblocks import make_strategy
from clap.navsim.settings import IngestSettings
from clap.errors import ClapError
from tests.fixtures.navsim_logs import SPLIT, fixture_frames, write_fixture_log


def ingest(sample, catalog_root, strategy="geofence"):
    settings = IngestSettings(split=sample.split, strategy=strategy,
                              geofence=str(sample.geofence) if strategy == "geofence" else None)
    rb = make_strategy(settings.strategy, settings.geofence)
    cat = Catalog(catalog_root)
    staged = [stage_log(cat, ref, settings, rb) for ref in discover_logs(sample.root, sample.split)]
    return cat, commit_ingest(cat, staged, settings, ingest_config_hash(settings, rb), "test-code", str(sample.root))


def test_sample_tables_have_the_expected_rows(sample_readonly, tmp_path):
    cat, result = ingest(sample_readonly, tmp_path / "cat")
    assert (result.n_logs, result.n_raw_frames, result.n_frames) == (3, 92, 92)
    # log A: 40 frames -> 29 samples; log B: two 14-frame runs -> 3 + 3; log C: 24 -> 13, less the missing image
    assert result.n_samples == 29 + 6 + 12
    assert result.written == ("quarantine", "frames", "annotations", "samples", "routes")
    frames = cat.read_table("frames")
    assert frames.num_rows == 92 and set(frames["split"].to_pylist()) == {"mini"}
    quarantine = cat.read_table("quarantine").to_pylist()
    assert [q["action"] for q in quarantine] == ["kept_pose_only"]
    assert sample_readonly.missing_image in quarantine[0]["reason"]
    missing = frames.filter(pc.equal(frames["token"], quarantine[0]["token"])).to_pylist()[0]
    assert missing["missing_cameras"] == ["CAM_F0"] and not missing["is_sample"]


def test_gap_log_has_two_runs_and_windows_never_span_the_gap(sample_readonly, tmp_path):
    cat, _ = ingest(sample_readonly, tmp_path / "cat")
    frames = cat.read_table("frames").to_pandas()
    gap = frames[frames.log_name == sample_readonly.gap_log].sort_values("timestamp_us")
    assert gap.run_index.tolist() == [0] * 14 + [1] * 14
    assert math.isnan(gap.heading_change.iloc[14]) and gap.heading_change.iloc[15] == pytest.approx(0.15 * 0.5)
    assert gap.is_sample.sum() == 6
    routes = cat.read_table("routes").to_pandas()
    assert sorted(routes[routes.log_name == sample_readonly.gap_log].n_frames) == [14, 14]


def test_samples_of_the_straight_log_move_at_constant_speed(sample_readonly, tmp_path):
    cat, _ = ingest(sample_readonly, tmp_path / "cat")
    samples = cat.read_table("samples").to_pandas()
    straight = samples[samples.log_name == sample_readonly.log_names[0]]
    for fut in straight.future:
        fut = np.array([list(r) for r in fut])
        np.testing.assert_allclose(fut[:, 0], 8.0 * 0.5 * np.arange(1, 9), atol=1e-6)
        np.testing.assert_allclose(fut[:, 1:], 0.0, atol=1e-6)


def test_routes_and_samples_agree(sample_readonly, tmp_path):
    cat, _ = ingest(sample_readonly, tmp_path / "cat")
    routes = cat.read_table("routes").to_pandas()
    samples = cat.read_table("samples").to_pandas()
    assert routes.n_frames.max() <= 14 and (routes.n_frames == routes.tokens.map(len)).all()
    token_route = {t: r for r, toks in zip(routes.route_id, routes.tokens) for t in toks}
    for token, route_id in zip(samples.token, samples.route_id):
        assert token_route.get(token) == route_id
    # log C re-enters rb-east-1, which log A also crosses: one roadblock, two logs
    east1 = routes[routes.roadblock_id == "rb-east-1"]
    assert east1.log_name.nunique() == 2


def test_navsim_route_strategy_keys_by_scene_route(sample_readonly, tmp_path):
    cat, _ = ingest(sample_readonly, tmp_path / "cat", strategy="navsim-route")
    assert set(cat.read_table("frames")["roadblock_id"].to_pylist()) == {"10001|10002", "20001", "10001"}


def test_unchanged_rerun_commits_nothing_and_a_change_commits_once(sample, tmp_path):
    cat, first = ingest(sample, tmp_path / "cat")
    _, again = ingest(sample, tmp_path / "cat")
    assert again.written == () and again.versions == first.versions
    (Path(sample.root) / "sensor_blobs" / sample.split / sample.missing_image).write_bytes(b"\xff\xd8\xff")
    _, healed = ingest(sample, tmp_path / "cat")
    assert set(healed.written) == set(first.written) and healed.n_quarantined == 0
    assert all(healed.versions[t] == first.versions[t] + 1 for t in first.versions)
    assert cat.read_table("quarantine", first.versions["quarantine"]).num_rows == 1  # old version kept


def test_splits_live_side_by_side(sample, tmp_path):
    cat, _ = ingest(sample, tmp_path / "cat")
    other = Path(sample.root) / "navsim_logs" / "test"
    other.mkdir(parents=True)
    (Path(sample.root) / "navsim_logs" / sample.split / f"{sample.log_names[0]}.pkl").rename(other / f"{sample.log_names[0]}.pkl")
    settings = IngestSettings(split="test")
    rb = make_strategy("navsim-route")
    staged = [stage_log(cat, ref, settings, rb) for ref in discover_logs(sample.root, "test")]
    commit_ingest(cat, staged, settings, ingest_config_hash(settings, rb), "test-code", str(sample.root))
    frames = cat.read_table("frames")
    assert set(frames["split"].to_pylist()) == {"mini", "test"}
    assert frames.filter(pc.equal(frames["split"], "mini")).num_rows == 92


def test_settings_are_checked():
    with pytest.raises(ClapError, match="needs a geofence file"):
        IngestSettings(split="mini", strategy="geofence")
    with pytest.raises(ClapError, match="plain folder name"):
        IngestSettings(split="a/b")
    with pytest.raises(ClapError, match="max_gap_s"):
        IngestSettings(split="mini", max_gap_s=0.4)


def test_discovery_fails_clearly_on_a_wrong_root(tmp_path):
    with pytest.raises(ClapError, match="navsim_logs/<split>"):
        discover_logs(tmp_path, "mini")
    (tmp_path / "navsim_logs" / "mini").mkdir(parents=True)
    with pytest.raises(ClapError, match="holds no .pkl"):
        discover_logs(tmp_path, "mini")


def test_fingerprint_sees_the_camera_listing(sample):
    before = {r.log_name: r.fingerprint for r in discover_logs(sample.root, sample.split)}
    (Path(sample.root) / "sensor_blobs" / sample.split / sample.missing_image).write_bytes(b"x")
    after = {r.log_name: r.fingerprint for r in discover_logs(sample.root, sample.split)}
    changed = [name for name in before if before[name] != after[name]]
    assert changed == [sample.log_names[2]]


# ------------------------------------------------------------------ hostile logs (docs/ingestion.md, Quarantine)
def _ingest_one(root: Path, frames: list, name: str = "log-a") -> tuple[list[dict], pa.Table]:
    """``frames`` through the ingest task's function; their camera files are already written."""
    path = write_fixture_log(root, frames, name=name, images=False)
    tables = ingest_log(path, root, IngestSettings(split=SPLIT), make_strategy("navsim-route"))
    return tables.quarantine.to_pylist(), tables.frames


def test_sensor_paths_that_leave_sensor_blobs_are_quarantined_and_the_rest_ingested(tmp_path):
    # the attack: a log naming files outside the split's sensor folder, which later stages would open
    frames = fixture_frames(n=16)
    hostile = {3: ("CAM_F0", "../../../../etc/hostname"), 5: ("CAM_B0", "/etc/hostname"),
               7: ("CAM_L2", "log-a/CAM_L2/../../../../../etc/hostname"), 9: ("lidar", "../../secret.pcd"),
               11: ("lidar", "/etc/hostname")}
    original = copy.deepcopy(frames)
    for i, (cam, path) in hostile.items():
        if cam == "lidar":
            frames[i]["lidar_path"] = path
        else:
            frames[i]["cams"][cam]["data_path"] = path
    write_fixture_log(tmp_path, original)  # the images of every frame exist under their proper names
    quarantine, table = _ingest_one(tmp_path, frames)
    assert [(q["frame_index"], q["action"]) for q in quarantine] == [(i, "dropped_frame") for i in sorted(hostile)]
    for q in quarantine:
        cam, path = hostile[q["frame_index"]]
        field = "lidar_path" if cam == "lidar" else f"cams['{cam}'].data_path"
        assert q["reason"].startswith(f"navsim_logs/{SPLIT}/log-a.pkl frame {q['frame_index']} (token ")
        assert f"{field} {path!r}" in q["reason"], q["reason"]
        assert ("is absolute" if path.startswith("/") else "climbs out of the folder with '..'") in q["reason"]
        assert f"expected a path relative to sensor_blobs/{SPLIT}" in q["reason"]
    assert table.num_rows == 16 - len(hostile)
    paths = [p for cam in CAMERAS for p in table.column(cam.lower()).to_pylist()] + table["lidar_path"].to_pylist()
    assert not [p for p in paths if p.startswith("/") or ".." in p.split("/")]


def test_a_sensor_folder_linked_from_elsewhere_is_followed(tmp_path):
    # paths are judged as written: a symbolic link inside sensor_blobs is the operator's (clap/navsim/view.py links
    # whole log folders), so a linked log folder ingests like a copied one
    frames = fixture_frames(n=14)
    write_fixture_log(tmp_path / "store", frames)
    (tmp_path / "sensor_blobs" / SPLIT).mkdir(parents=True)
    os.symlink(tmp_path / "store" / "sensor_blobs" / SPLIT / "log-a", tmp_path / "sensor_blobs" / SPLIT / "log-a")
    quarantine, table = _ingest_one(tmp_path, frames)
    assert quarantine == [] and table.num_rows == 14


@pytest.mark.parametrize("key, value", [
    ("token", "a\ud800b"),  # a lone surrogate: Python holds it, UTF-8 (and so Arrow) cannot
    ("scene_token", "\udcff"),
    ("map_location", "us-nv-\ud800"),
    ("roadblock_ids", ["10001", "\ud800"]),
    ("cam", "log-a/CAM_F0/\udcff.jpg"),
    ("lidar_path", "log-a/MergedPointCloud/\ud800.pcd"),
    ("cam", "log-a/CAM_F0/a\x00b.jpg"),
    ("cam", "log-a/CAM_F0/" + "x" * 300 + ".jpg"),  # a file name no file system takes
])
def test_strings_the_catalog_cannot_store_drop_their_frame(tmp_path, key, value):
    frames = fixture_frames(n=14)
    write_fixture_log(tmp_path, copy.deepcopy(frames))
    if key == "cam":
        frames[6]["cams"]["CAM_F0"]["data_path"] = value
    else:
        frames[6][key] = value
    quarantine, table = _ingest_one(tmp_path, frames)
    assert [(q["frame_index"], q["action"]) for q in quarantine] == [(6, "dropped_frame")], quarantine
    reason = quarantine[0]["reason"]
    assert reason.startswith(f"navsim_logs/{SPLIT}/log-a.pkl frame 6") and len(reason) < 600, reason
    assert table.num_rows == 13


def test_a_log_file_name_that_is_not_utf8_is_refused_by_name(tmp_path):
    write_fixture_log(tmp_path, fixture_frames(n=12))
    folder = tmp_path / "navsim_logs" / SPLIT
    os.rename(os.fsencode(folder / "log-a.pkl"), os.fsencode(folder) + b"/log-\xff.pkl")
    with pytest.raises(ClapError, match=r"the file name 'log-\\udcff.pkl' is not UTF-8; rename it"):
        discover_logs(tmp_path, SPLIT)
