"""Ingestion of the NAVSIM sample through the library path: tables, idempotent commits."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pytest

from clap.catalog import Catalog
from clap.navsim.commit import commit_ingest, ingest_config_hash, stage_log
from clap.navsim.discover import discover_logs
from clap.navsim.roadblocks import make_strategy
from clap.navsim.settings import IngestSettings
from clap.errors import ClapError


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
    assert result.written == ("quarantine", "frames", "samples", "routes")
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
