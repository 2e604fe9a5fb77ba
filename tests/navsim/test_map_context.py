"""Map context from a geofence's properties: the world's map, maps that lack properties, malformed maps."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from clap.errors import ClapError, InputFormatError
from clap.navsim.map_context import UNKNOWN_CONTEXT, MapContext, map_context_for, read_map_context
from clap.sim.road import LANE_WIDTH, LEFT_EDGE, RIGHT_EDGE
from clap.sim.world import LANE_COUNT, _world
from clap.sim.presets import preset

SQUARE = {"type": "Polygon", "coordinates": [[[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]]]}


def _write(tmp_path, properties: list, name="map.geojson"):
    path = tmp_path / name
    features = [{"type": "Feature", "properties": p, "geometry": SQUARE} for p in properties]
    path.write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    return path


def test_the_world_map_gives_every_roadblock_its_context(tiny_world):  # noqa: F811
    contexts = read_map_context(tiny_world / "maps" / "roadblocks.geojson")
    oracle = pd.read_parquet(tiny_world / "oracle" / "labels.parquet")
    assert set(oracle.roadblock_id) <= set(contexts)
    for rb, context in contexts.items():
        kind = rb.split("-", 2)[2]  # e.g. main-003-stop_sign
        assert context.intersection == ("yes" if kind in ("stop_sign", "crosswalk") else "no"), rb
        assert context.lane_count == "2"
        assert context.road_type == {"main": "arterial", "suburb": "residential"}[rb.split("-")[0]]
    assert {c.road_type for c in contexts.values()} == {"arterial", "residential"}


def test_intersection_follows_what_the_layouts_draw():
    """stop_sign lays a crossing road (a road-surface mark), crosswalk a pedestrian crossing; no other kind has one."""
    for scene in _world(preset("demo"), 0).values():  # every type: tiny has three
        for block in scene.blocks:
            layout = block.layout
            crossing_road = any(not m.paint for m in layout.marks)
            assert crossing_road == (layout.kind == "stop_sign")
            assert (layout.crosswalk_at is not None) == (layout.kind == "crosswalk")


def test_lane_count_comes_from_the_road_constants():
    assert LANE_COUNT == 2 == (LEFT_EDGE - RIGHT_EDGE) / LANE_WIDTH


def test_a_map_without_the_properties_gives_unknown(tmp_path):
    path = _write(tmp_path, [
        {"roadblock_id": "bare"},
        {"roadblock_id": "lanes", "lane_count": 3},
        {"roadblock_id": "plain", "intersection": False, "road_type": "collector", "kind": "ordinary"},
        {"roadblock_id": "nulls", "intersection": None, "lane_count": None, "road_type": None},
        {"roadblock_id": 17, "intersection": True},
    ])
    contexts = read_map_context(path)
    assert contexts == {
        "bare": UNKNOWN_CONTEXT,
        "lanes": MapContext("unknown", "3", "unknown"),
        "plain": MapContext("no", "unknown", "collector"),
        "nulls": UNKNOWN_CONTEXT,
        "17": MapContext("yes", "unknown", "unknown"),  # numeric ids keyed as text, as the geofence strategy does
    }


def test_an_absent_roadblock_or_no_map_is_unknown_everywhere(tmp_path):
    contexts = read_map_context(_write(tmp_path, [{"roadblock_id": "a", "intersection": True, "lane_count": 2,
                                                   "road_type": "arterial"}]))
    assert map_context_for(contexts, "a") == MapContext("yes", "2", "arterial")
    assert map_context_for(contexts, "elsewhere") == UNKNOWN_CONTEXT == MapContext("unknown", "unknown", "unknown")
    assert map_context_for(contexts, None) == UNKNOWN_CONTEXT
    assert read_map_context(None) == {}
    assert map_context_for(read_map_context(None), "a") == UNKNOWN_CONTEXT


def test_a_roadblock_drawn_twice_must_agree(tmp_path):
    same = {"roadblock_id": "a", "lane_count": 2}
    assert read_map_context(_write(tmp_path, [same, same])) == {"a": MapContext("unknown", "2", "unknown")}
    with pytest.raises(InputFormatError, match="features 0 and 1 both have roadblock_id 'a'"):
        read_map_context(_write(tmp_path, [same, {"roadblock_id": "a", "lane_count": 4}], "twice.geojson"))


@pytest.mark.parametrize("properties, needle", [
    ({"intersection": "yes"}, "intersection 'yes'; expected true or false"),
    ({"intersection": 1}, "intersection 1; expected true or false"),
    ({"lane_count": 0}, "lane_count 0; expected a positive integer"),
    ({"lane_count": 2.5}, "lane_count 2.5; expected a positive integer"),
    ({"lane_count": "2"}, "lane_count '2'; expected a positive integer"),
    ({"lane_count": True}, "lane_count True; expected a positive integer"),
    ({"road_type": 7}, "road_type 7; expected a non-empty word"),
    ({"road_type": " "}, "road_type ' '; expected a non-empty word"),
])
def test_a_property_of_the_wrong_type_is_refused_with_file_and_feature(tmp_path, properties, needle):
    path = _write(tmp_path, [{"roadblock_id": "ok"}, {"roadblock_id": "rb-7", **properties}], "bad.geojson")
    with pytest.raises(InputFormatError, match="bad.geojson: feature 1 \\(rb-7\\)") as info:
        read_map_context(path)
    assert needle in str(info.value)


@pytest.mark.parametrize("text, needle", [
    ("{not json", "not valid JSON"),
    (json.dumps({"type": "Feature"}), "expected a GeoJSON FeatureCollection"),
    (json.dumps({"type": "FeatureCollection", "features": {}}), "expected a GeoJSON FeatureCollection"),
    (json.dumps({"type": "FeatureCollection", "features": [42]}), "feature 0 is a int; expected a GeoJSON Feature"),
    (json.dumps({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {"kind": "x"}}]}),
     "feature 0 has no 'roadblock_id'"),
    (json.dumps({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": [1]}]}),
     "feature 0 has properties of type list"),
])
def test_malformed_maps_fail_clearly(tmp_path, text, needle):
    path = tmp_path / "broken.geojson"
    path.write_text(text)
    with pytest.raises(InputFormatError, match="broken.geojson") as info:
        read_map_context(path)
    assert needle in str(info.value)


def test_a_missing_map_file_is_one_clear_error(tmp_path):
    with pytest.raises(ClapError, match="nope.geojson does not exist"):
        read_map_context(tmp_path / "nope.geojson")


def test_map_context_checks_its_values():
    with pytest.raises(ValueError, match="intersection"):
        MapContext("maybe", "2", "arterial")
    with pytest.raises(ValueError, match="lane_count"):
        MapContext("yes", "0", "arterial")
    with pytest.raises(ValueError, match="road_type"):
        MapContext("yes", "2", "")


def test_the_demo_maps_stop_sign_and_crosswalk_as_intersections(tmp_path):
    """The map file the world writes (tiny has no crosswalk: the demo world has every type)."""
    from clap.sim.world import _geofence

    path = tmp_path / "roadblocks.geojson"
    path.write_text(json.dumps(_geofence(_world(preset("demo"), 0))))
    contexts = read_map_context(path)
    yes = {rb.split("-", 2)[2] for rb, c in contexts.items() if c.intersection == "yes"}
    assert yes == {"stop_sign", "crosswalk"}
