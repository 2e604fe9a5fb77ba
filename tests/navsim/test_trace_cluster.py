"""The trace-cluster roadblock strategy: fit on an ingested world, agreement with the geofence, determinism, the model
file, assignment, the strategy's errors and an ingestion through it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score
from typer.testing import CliRunner

from clap.catalog import Catalog
from clap.errors import ClapError, InputFormatError
from clap.navsim.staging import commit_ingest, ingest_config_hash, stage_log
from clap.navsim.discover import discover_logs
from clap.navsim.roadblocks import make_strategy
from clap.navsim.settings import IngestSettings
from clap.navsim.trace_cluster import (TraceClusterModel, TraceClusterSettings, TraceClusterStrategy,
                                       adjusted_rand_against, fit_trace_clusters, read_trace_frames)
from clap.sim.catalog import ingest_world

# The tiny world (seed 3) gave ARI 0.968 on trainval and 0.970 on all three splits; the demo worlds of seeds 0-2
# gave 0.939-0.959 on trainval (docs/ingestion.md). KMeans (5 seeds) and Ward linkage on the same points reached
# 0.57-0.89 there. A floor of 0.9 sits below every world measured and above what those baselines reached.
ARI_FLOOR = 0.9


@pytest.fixture(scope="module")
def catalog(tiny_world, tmp_path_factory) -> Catalog:  # noqa: F811
    """The tiny world ingested with its geofence: roadblock_id is the geofence's."""
    return ingest_world(tiny_world, Catalog(tmp_path_factory.mktemp("trace-catalog")))


@pytest.fixture(scope="module")
def frames(catalog):
    return read_trace_frames(catalog, "trainval")


@pytest.fixture(scope="module")
def model(frames) -> TraceClusterModel:
    return fit_trace_clusters(frames["x"], frames["y"], frames["heading"])


def _two_way_road(length=450.0, traversals=4, seed=0):
    """A straight road driven both ways: eastbound in lane y = 0, westbound in lane y = 3.5, frames ~6 m apart."""
    rng = np.random.default_rng(seed)
    x, y, h, direction = [], [], [], []
    for _ in range(traversals):
        s = np.arange(rng.uniform(0, 6), length, 6.0)
        x += [s, s[::-1]]
        y += [rng.normal(0, 0.1, len(s)), 3.5 + rng.normal(0, 0.1, len(s))]
        h += [np.zeros(len(s)), np.full(len(s), np.pi)]
        direction += [np.zeros(len(s)), np.ones(len(s))]
    return tuple(np.concatenate(a) for a in (x, y, h, direction))


def test_clusters_agree_with_the_geofence_roadblocks(model, frames):
    ari = adjusted_rand_against(model, frames)
    print(f"trace clusters on the tiny world's trainval: {model.n_clusters} clusters for "
          f"{frames.roadblock_id.nunique()} geofence roadblocks, ARI {ari:.3f}")
    assert model.n_clusters == frames.roadblock_id.nunique()  # the length along the road counts the roadblocks
    assert ari > ARI_FLOOR
    assert model.n_frames == len(frames) and model.n_cells < len(frames)
    assert all(rb is not None for rb in model.assign(frames["x"], frames["y"], frames["heading"]))


def test_the_two_directions_of_one_road_separate():
    x, y, h, direction = _two_way_road()
    m = fit_trace_clusters(x, y, h)
    labels = np.array(m.assign(x, y, h))
    assert m.n_clusters == 10  # 450 m / 90 m, each way
    for k in m.ids:
        assert len(set(direction[labels == k])) == 1, f"{k} mixes both directions"


def test_the_fit_is_deterministic_and_ignores_frame_order(frames, model):
    again = fit_trace_clusters(frames["x"], frames["y"], frames["heading"])
    shuffled = frames.sample(frac=1.0, random_state=7)
    other_order = fit_trace_clusters(shuffled["x"], shuffled["y"], shuffled["heading"])
    assert again.to_json() == model.to_json() == other_order.to_json()


def test_extent_sets_the_piece_length():
    x, y, h, _ = _two_way_road()
    assert fit_trace_clusters(x, y, h, TraceClusterSettings(extent_m=45.0)).n_clusters == 20


def test_save_and_load_round_trip(model, frames, tmp_path):
    path = model.save(tmp_path / "traces.json")
    assert [p.name for p in tmp_path.iterdir()] == ["traces.json"]  # atomic write: no temporary file left
    loaded = TraceClusterModel.load(path)
    assert loaded.to_json() == model.to_json() and loaded.settings == model.settings
    np.testing.assert_array_equal(loaded.centroids, model.centroids)
    args = frames["x"], frames["y"], frames["heading"]
    assert loaded.assign(*args) == model.assign(*args)


def test_assign_gives_none_beyond_the_radius():
    x, y, h, _ = _two_way_road()
    m = fit_trace_clusters(x, y, h, TraceClusterSettings(radius_m=30.0))
    near, off_road, far = m.assign([45.0, 45.0, 5000.0], [0.0, 40.0, 0.0], [0.0, 0.0, 0.0])
    assert near is not None and off_road is None and far is None
    assert m.assign([], [], []) == []


def test_the_strategy_needs_the_heading(model, tmp_path):
    strategy = TraceClusterStrategy(model.save(tmp_path / "traces.json"))
    assert strategy.name == "trace-cluster"
    xy = model.centroids[:2, :2]
    with pytest.raises(ClapError, match="needs each frame's heading"):
        strategy.assign(xy, [[], []])
    heading = np.arctan2(model.centroids[:2, 3], model.centroids[:2, 2])
    assert strategy.assign(xy, [[], []], heading=heading) == list(model.ids[:2])
    with pytest.raises(ClapError, match="2 positions but 1 headings"):
        strategy.assign(xy, [[], []], heading=heading[:1])


def test_fingerprint_follows_the_model_file(model, tmp_path):
    x, y, h, _ = _two_way_road()
    a = TraceClusterStrategy(model.save(tmp_path / "a.json"))
    b = TraceClusterStrategy(fit_trace_clusters(x, y, h).save(tmp_path / "b.json"))
    c = TraceClusterStrategy(model.save(tmp_path / "c.json"))
    assert a.fingerprint() == c.fingerprint() != b.fingerprint()
    assert a.fingerprint().startswith("trace-cluster:")


def test_make_strategy_and_the_settings_know_trace_cluster(model, tmp_path):
    path = model.save(tmp_path / "traces.json")
    assert isinstance(make_strategy("trace-cluster", path), TraceClusterStrategy)
    with pytest.raises(ClapError, match="needs a model file"):
        make_strategy("trace-cluster")
    with pytest.raises(ClapError, match="does not exist; write one with clap navsim fit-traces"):
        make_strategy("trace-cluster", tmp_path / "missing.json")
    with pytest.raises(ClapError, match="'geofence', 'navsim-route', 'trace-cluster'"):
        make_strategy("clusters")
    assert IngestSettings(split="trainval", strategy="trace-cluster", geofence=str(path)).geofence == str(path)
    with pytest.raises(ClapError, match="the trace-cluster strategy needs a model file"):
        IngestSettings(split="trainval", strategy="trace-cluster")
    with pytest.raises(ClapError, match="navsim-route strategy takes no file"):
        IngestSettings(split="trainval", geofence=str(path))
    with pytest.raises(ClapError, match="expected one of 'geofence', 'navsim-route', 'trace-cluster'"):
        IngestSettings(split="trainval", strategy="clusters")


@pytest.mark.parametrize("change, needle", [
    (lambda d: d.update(format="geojson"), "not a trace-cluster model"),
    (lambda d: d.update(version=99), "model version 99"),
    (lambda d: d.pop("centroids"), "lacks ['centroids']"),
    (lambda d: d["settings"].update(colour=1), "unknown trace-cluster settings ['colour']"),
    (lambda d: d["settings"].update(radius_m=-1), "radius_m = -1 must be a positive number"),
    (lambda d: d.update(centroids=[[1.0, 2.0]] * len(d["ids"])), "centroids must be (K, 4)"),
    (lambda d: d.update(ids=d["ids"][:-1]), "distinct keys, one per centroid"),
])
def test_bad_model_files_fail_clearly(model, tmp_path, change, needle):
    doc = json.loads(model.to_json())
    change(doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputFormatError, match="bad.json") as info:
        TraceClusterModel.load(path)
    assert needle in str(info.value)
    path.write_text("{not json")
    with pytest.raises(InputFormatError, match="not valid JSON"):
        TraceClusterStrategy(path)


def test_settings_are_checked():
    with pytest.raises(ClapError, match="extent_m = 0 must be a positive number"):
        TraceClusterSettings(extent_m=0)
    with pytest.raises(ClapError, match="two directions of one road link"):
        TraceClusterSettings(heading_scale_m=10.0, link_radius_m=25.0)
    with pytest.raises(ClapError, match="at least twice cell_m"):
        TraceClusterSettings(cell_m=20.0)


def test_fit_refuses_bad_frames():
    with pytest.raises(ClapError, match="no frames"):
        fit_trace_clusters([], [], [])
    with pytest.raises(ClapError, match="heading of frame 1 is nan"):
        fit_trace_clusters([0.0, 1.0], [0.0, 0.0], [0.0, np.nan])
    with pytest.raises(ClapError, match="2, 2 and 1 values"):
        fit_trace_clusters([0.0, 1.0], [0.0, 0.0], [0.0])


def test_agreement_needs_frames_with_a_roadblock(model, frames):
    with pytest.raises(ClapError, match="no frame has a roadblock_id"):
        adjusted_rand_against(model, frames.assign(roadblock_id=None))


def test_ingest_with_the_trace_cluster_strategy(tiny_world, catalog, model, tmp_path):  # noqa: F811
    """--strategy trace-cluster through the library's ingestion path: the clusters become the roadblocks."""
    path = model.save(tmp_path / "traces.json")
    settings = IngestSettings(split="trainval", strategy="trace-cluster", geofence=str(path))
    strategy = make_strategy(settings.strategy, settings.geofence)
    cat = Catalog(tmp_path / "cat")
    staged = [stage_log(cat, ref, settings, strategy) for ref in discover_logs(tiny_world, "trainval")]
    result = commit_ingest(cat, staged, settings, ingest_config_hash(settings, strategy), "test-code", str(tiny_world))
    assert result.n_frames == len(read_trace_frames(catalog, "trainval"))
    mine = cat.read_table("frames", columns=["token", "roadblock_id"]).to_pandas().set_index("token")
    fence = catalog.read_table("frames", columns=["token", "roadblock_id", "split"]).to_pandas()
    fence = fence[fence.split == "trainval"].set_index("token")
    assert set(mine.roadblock_id) <= set(model.ids)
    ari = adjusted_rand_score(fence.roadblock_id, mine.roadblock_id.loc[fence.index])
    assert ari > ARI_FLOOR
    routes = cat.read_table("routes").to_pandas()
    assert set(routes.roadblock_id) <= set(model.ids) and routes.n_frames.max() <= settings.max_route_frames
    fence_file = str(tiny_world / "maps" / "roadblocks.geojson")
    by_fence = IngestSettings(split="trainval", strategy="geofence", geofence=fence_file)
    assert ingest_config_hash(settings, strategy) != ingest_config_hash(by_fence, make_strategy("geofence", fence_file))


def test_fit_traces_command(catalog, tmp_path):
    from clap_cli.main import app

    out = tmp_path / "traces.json"
    result = CliRunner().invoke(app, ["navsim", "fit-traces", "--catalog", str(catalog.root), "--split", "trainval",
                                      "--out", str(out)])
    assert result.exit_code == 0, result.output
    from clap.sim.presets import preset

    # one cluster per roadblock the trainval logs drive: the main road's long-tail ones and the ordinary ones between
    main = 2 * len(preset("tiny").scenario_types) + 1
    assert f"{main} trace clusters from" in result.output and "adjusted Rand index" in result.output
    assert TraceClusterModel.load(out).n_clusters == main
    missing = CliRunner().invoke(app, ["navsim", "fit-traces", "--catalog", str(catalog.root), "--split", "nope",
                                       "--out", str(out)])
    assert missing.exit_code == 1 and "no frames of split 'nope'" in missing.output


@pytest.mark.usefixtures("prefect_harness")
def test_clap_ingest_takes_the_trace_cluster_strategy(tiny_world, model, tmp_path):  # noqa: F811
    from clap_cli.main import app

    path = model.save(tmp_path / "traces.json")
    cat = tmp_path / "cat"
    result = CliRunner().invoke(app, ["ingest", "--navsim-root", str(tiny_world), "--split", "trainval",
                                      "--strategy", "trace-cluster", "--roadblocks", str(path), "--catalog", str(cat)])
    assert result.exit_code == 0, result.output
    frames = Catalog(cat).read_table("frames", columns=["roadblock_id"]).to_pandas()
    assert set(frames.roadblock_id.dropna()) <= set(model.ids) and frames.roadblock_id.notna().any()
    lacking = CliRunner().invoke(app, ["ingest", "--navsim-root", str(tiny_world), "--split", "trainval",
                                       "--strategy", "trace-cluster", "--catalog", str(cat)])
    assert lacking.exit_code == 1 and "error:" in lacking.output and "Traceback" not in lacking.output
