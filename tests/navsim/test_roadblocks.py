"""Roadblock assignment: geofence point-in-polygon and the NAVSIM route key."""

import json

import numpy as np
import pytest

from clap.errors import ClapError, InputFormatError
from clap.navsim.roadblocks import GeofenceStrategy, NavsimRouteStrategy, make_strategy


def _square(x0, y0, size):
    return {"type": "Polygon", "coordinates": [[[x0, y0], [x0 + size, y0], [x0 + size, y0 + size], [x0, y0 + size], [x0, y0]]]}


def _write(tmp_path, features, name="fence.geojson"):
    path = tmp_path / name
    path.write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    return path


def _feature(rb, geometry):
    return {"type": "Feature", "properties": {"roadblock_id": rb}, "geometry": geometry}


def test_points_get_the_polygon_that_covers_them(tmp_path):
    fence = GeofenceStrategy(_write(tmp_path, [_feature("A", _square(0, 0, 10)), _feature("B", _square(20, 0, 10))]))
    xy = np.array([[5, 5], [25, 1], [15, 5], [-1, -1], [10, 5]])
    assert fence.assign(xy, [[]] * 5) == ["A", "B", None, None, "A"]  # a point on the border counts


def test_overlapping_polygons_give_the_smallest(tmp_path):
    fence = GeofenceStrategy(_write(tmp_path, [_feature("road", _square(0, 0, 100)), _feature("cones", _square(40, 40, 5))]))
    assert fence.assign(np.array([[42, 42], [10, 10]]), [[], []]) == ["cones", "road"]


def test_multipolygon_and_numeric_ids(tmp_path):
    multi = {"type": "MultiPolygon", "coordinates": [_square(0, 0, 1)["coordinates"], _square(5, 5, 1)["coordinates"]]}
    fence = GeofenceStrategy(_write(tmp_path, [_feature(77, multi)]))
    assert fence.assign(np.array([[0.5, 0.5], [5.5, 5.5], [3, 3]]), [[]] * 3) == ["77", "77", None]


def test_fingerprint_follows_the_file_content(tmp_path):
    a = GeofenceStrategy(_write(tmp_path, [_feature("A", _square(0, 0, 10))], "a.geojson"))
    b = GeofenceStrategy(_write(tmp_path, [_feature("A", _square(0, 0, 11))], "b.geojson"))
    c = GeofenceStrategy(_write(tmp_path, [_feature("A", _square(0, 0, 10))], "c.geojson"))
    assert a.fingerprint() != b.fingerprint() and a.fingerprint() == c.fingerprint()


@pytest.mark.parametrize("doc, needle", [
    ({"type": "Feature"}, "expected a GeoJSON FeatureCollection"),
    ({"type": "FeatureCollection", "features": []}, "has no features"),
    ({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {}, "geometry": _square(0, 0, 1)}]},
     "feature 0 has no 'roadblock_id'"),
    ({"type": "FeatureCollection", "features": [_feature("L", {"type": "LineString", "coordinates": [[0, 0], [1, 1]]})]},
     "is a LineString; expected a Polygon"),
    ({"type": "FeatureCollection", "features": [_feature("bow", {"type": "Polygon", "coordinates": [[[0, 0], [1, 1], [1, 0], [0, 1], [0, 0]]]})]},
     "is not a valid polygon"),
])
def test_bad_geofence_files_fail_clearly(tmp_path, doc, needle):
    path = tmp_path / "bad.geojson"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputFormatError, match="bad.geojson") as info:
        GeofenceStrategy(path)
    assert needle in str(info.value)


def test_missing_and_unparsable_geofence(tmp_path):
    with pytest.raises(ClapError, match="does not exist"):
        GeofenceStrategy(tmp_path / "nope.geojson")
    (tmp_path / "x.geojson").write_text("{not json")
    with pytest.raises(InputFormatError, match="not valid JSON"):
        GeofenceStrategy(tmp_path / "x.geojson")


def test_navsim_route_uses_the_scene_route_as_key():
    strategy = NavsimRouteStrategy()
    assert strategy.assign(np.zeros((3, 2)), [["1", "2"], [], ["3"]]) == ["1|2", None, "3"]


def test_make_strategy_checks_its_arguments(tmp_path):
    with pytest.raises(ClapError, match="needs a GeoJSON"):
        make_strategy("geofence")
    with pytest.raises(ClapError, match="takes no geofence"):
        make_strategy("navsim-route", tmp_path / "f.geojson")
    with pytest.raises(ClapError, match="unknown roadblock strategy"):
        make_strategy("clusters")
