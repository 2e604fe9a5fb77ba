"""The partition from labels: empirical validation, spatial coherence, fine labels, and agreement with a reference."""

from __future__ import annotations

import pandas as pd
import pytest

from clap.errors import ClapError
from clap.partition.coherence import CandidateFrame, coherent_clusters
from clap.partition.labels import build_label_partition
from clap.partition.quality import compare_partitions
from clap.partition.settings import PartitionSettings
from clap.partition.validation import LabeledSegment, validate_route

TOKENS = [f"t{i}" for i in range(10)]


def test_validation_keeps_a_segment_only_above_the_route_mean_plus_delta():
    ade = dict(zip(TOKENS, [0.2, 0.2, 0.2, 2.0, 2.5, 0.1, 2.2, 0.2, 0.2, 0.2]))  # route mean 0.80
    kept, removed = validate_route(TOKENS, [LabeledSegment(3, 6, "a"), LabeledSegment(8, 9, "b")], ade, 0.5)
    # segment 3..6: mean 1.70 > 1.30; frame 5 (0.1) lies below the route mean and becomes normal
    assert [c.token for c in kept] == ["t3", "t4", "t6"]
    reasons = {d.token: d.reason for d in removed}
    assert "below the route mean" in reasons["t5"]
    assert "is not above the route mean" in reasons["t8"] and "segment 1 (b)" in reasons["t9"]
    kept, _ = validate_route(TOKENS, [LabeledSegment(3, 6, "a")], ade, 1.0)  # 1.70 is not above 0.80 + 1.0
    assert kept == []


def test_validation_ignores_frames_without_a_prediction():
    ade = {"t0": 0.1, "t1": 0.1, "t2": 3.0, "t3": 3.0}  # t4.. have no planner sample
    kept, removed = validate_route(TOKENS, [LabeledSegment(2, 5, "a")], ade, 0.5)
    assert [c.token for c in kept] == ["t2", "t3"]
    assert {d.token for d in removed} == {"t4", "t5"}


def _frames(points, route="r1", label="a"):
    return [CandidateFrame(f"{route}-{i}", route, x, y, label) for i, (x, y) in enumerate(points)]


def test_coherence_drops_isolated_frames_and_small_clusters_and_names_the_reason():
    settings = PartitionSettings(eps_m=7.0, min_samples=2, min_cluster_frames=3)
    chain = _frames([(0, 0), (5, 0), (10, 0), (15, 0)])
    stray = _frames([(200, 0)], route="r2")
    pair = _frames([(400, 0), (405, 0)], route="r3")
    clusters, removed = coherent_clusters(chain + stray + pair, settings)
    assert [sorted(c.tokens) for c in clusters] == [sorted(f.token for f in chain)]
    reasons = {d.token: d.reason for d in removed}
    assert reasons["r2-0"].startswith("isolated")
    assert "a cluster of 2 frames, fewer than 3" in reasons["r3-0"]


def test_coherence_keeps_the_few_largest_clusters_and_votes_one_fine_label():
    settings = PartitionSettings(max_clusters=1, min_cluster_frames=2)
    big = _frames([(0, 0), (5, 0), (10, 0)], label="x") + _frames([(2, 1), (7, 1)], route="r2", label="y")
    small = _frames([(300, 0), (305, 0)], route="r3")
    clusters, removed = coherent_clusters(big + small, settings)
    assert len(clusters) == 1 and clusters[0].fine_label == "x" and len(clusters[0].tokens) == 5
    assert {d.token for d in removed} == {f.token for f in small}
    assert all("smaller than the roadblock's 1 largest" in d.reason for d in removed)


def test_coherence_drops_a_route_far_from_the_other_routes_in_its_cluster():
    settings = PartitionSettings(eps_m=7.0, max_route_offset_m=25.0)
    # a long chain: route r1 at 0-20 m, r2 at 5-25 m, r3 at 60-80 m, joined by r4's frames between them
    r1 = _frames([(0, 0), (5, 0), (10, 0), (15, 0), (20, 0)])
    r2 = _frames([(5, 1), (10, 1), (15, 1), (20, 1), (25, 1)], route="r2")
    bridge = _frames([(30, 0), (35, 0), (40, 0), (45, 0), (50, 0), (55, 0)], route="r4")
    r3 = _frames([(60, 0), (65, 0), (70, 0), (75, 0), (80, 0)], route="r3")
    clusters, removed = coherent_clusters(r1 + r2 + bridge + r3, settings)
    # centroids: r1 10 m, r2 15 m, r4 42.5 m, r3 70 m; r4 and r3 lie 27.5 m from their nearest other route
    assert [set(c.tokens) for c in clusters] == [{f.token for f in r1 + r2}]
    assert {d.token for d in removed} == {f.token for f in bridge + r3}
    assert all("lie 28 m from the nearest other route's" in d.reason for d in removed)


def test_a_partition_from_segments_has_the_oracle_columns_and_a_decision_for_every_proposed_frame():
    routes = pd.DataFrame({"route_id": ["A", "B"], "roadblock_id": ["rb", "rb"], "split": ["trainval"] * 2,
                           "tokens": [[f"a{i}" for i in range(8)], [f"b{i}" for i in range(8)]]})
    ade = {**{f"a{i}": v for i, v in enumerate([0.2, 0.2, 2.0, 2.5, 2.2, 0.2, 0.2, 0.2])},
           **{f"b{i}": v for i, v in enumerate([0.2, 0.2, 2.1, 2.4, 2.3, 0.2, 0.2])}}  # b7 has no sample
    xy = {**{f"a{i}": (5.0 * i, 0.0) for i in range(8)}, **{f"b{i}": (5.0 * i, 1.0) for i in range(8)}}
    labels = {"longitudinal": "speed_adapt", "lateral": "nudge_out", "component": "odd_construction",
              "uncertainty": "low", "reasoning": "cones"}
    segments = pd.DataFrame([{"route_id": "A", "segment_index": 0, "start_frame": 2, "end_frame": 4, **labels},
                             {"route_id": "B", "segment_index": 0, "start_frame": 2, "end_frame": 4, **labels},
                             {"route_id": "B", "segment_index": 1, "start_frame": 6, "end_frame": 7, **labels}])
    built = build_label_partition(routes, segments, ade, xy, "kinematic", PartitionSettings())
    part = built.partition.to_pandas()
    assert list(part.columns) == ["token", "roadblock_id", "split", "is_challenging", "fine_label", "source"]
    assert len(part) == 15 and "b7" not in set(part.token)  # only planner samples get a row
    assert set(part.token[part.is_challenging]) == {"a2", "a3", "a4", "b2", "b3", "b4"}
    assert set(part.fine_label.dropna()) == {"speed_adapt__nudge_out__odd_construction__low"}
    decisions = built.decisions.to_pandas()
    assert set(decisions.token) == {"a2", "a3", "a4", "b2", "b3", "b4", "b6", "b7"}
    assert built.counts["proposed"] == 8 and built.counts["challenging"] == 6


def test_precision_and_recall_against_a_reference():
    ours = pd.DataFrame({"token": list("abcdef"), "roadblock_id": ["r1"] * 3 + ["r2"] * 2 + ["r9"],
                         "is_challenging": [True, True, False, True, False, True]})
    ref = pd.DataFrame({"token": list("abcde"), "roadblock_id": ["r1"] * 3 + ["r2"] * 2,
                        "is_challenging": [True, False, True, True, True]})
    rows, outside = compare_partitions(ours, ref)
    overall = rows[-1]
    assert overall.roadblock_id == "overall" and overall.true_positives == 2
    assert overall.precision == pytest.approx(2 / 3) and overall.recall == pytest.approx(2 / 4)
    assert outside == 1


def test_partition_settings_refuse_nonsense():
    with pytest.raises(ClapError, match="delta"):
        PartitionSettings(delta=-1)


def test_the_test_splits_labels_do_not_look_at_the_frozen_planners_error():
    """The same route and segment: on trainval, validation drops the segment the frozen planner drives well; on
    test the label stands (only coherence, which reads positions, may drop it), unless validate_test asks for the
    paper's validation there too."""
    tokens = [f"c{i}" for i in range(8)]
    flat = {t: 0.3 for t in tokens}  # the planner is as good on the segment as anywhere on the route
    xy = {t: (5.0 * i, 0.0) for i, t in enumerate(tokens)}
    labels = {"longitudinal": "stop_static", "lateral": "lane_keep", "component": "yield_stop_high",
              "uncertainty": "low", "reasoning": "stop line"}
    segments = pd.DataFrame([{"route_id": "C", "segment_index": 0, "start_frame": 2, "end_frame": 5, **labels}])
    for split, settings, hard in (("trainval", PartitionSettings(), set()),
                                  ("test", PartitionSettings(), {"c2", "c3", "c4", "c5"}),
                                  ("test", PartitionSettings(validate_test=True), set())):
        routes = pd.DataFrame({"route_id": ["C"], "roadblock_id": ["rb"], "split": [split], "tokens": [tokens]})
        part = build_label_partition(routes, segments, flat, xy, "kinematic", settings).partition.to_pandas()
        assert set(part.token[part.is_challenging]) == hard, (split, settings)
    # and whatever the planner's error, the test labels are the same
    steep = {t: (3.0 if t in {"c3", "c4"} else 0.1) for t in tokens}
    routes = pd.DataFrame({"route_id": ["C"], "roadblock_id": ["rb"], "split": ["test"], "tokens": [tokens]})
    a = build_label_partition(routes, segments, flat, xy, "kinematic", PartitionSettings()).partition.to_pandas()
    b = build_label_partition(routes, segments, steep, xy, "kinematic", PartitionSettings()).partition.to_pandas()
    assert a.equals(b)
    # a proposed test frame that is no planner sample gets no partition row, and a decision saying why
    sparse = {t: v for t, v in flat.items() if t != "c4"}
    built = build_label_partition(routes, segments, sparse, xy, "kinematic", PartitionSettings())
    decisions = built.decisions.to_pandas().set_index("token")
    assert "c4" not in set(built.partition.to_pandas().token)
    assert decisions.loc["c4", "reason"] == "no planner prediction for this frame"
