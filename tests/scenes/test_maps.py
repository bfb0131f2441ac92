"""nuPlan map API: the fixture's upstream answers, devkit ordering semantics, map roots, bad input."""
from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import shapely

from pipelines.core.errors import ConfigError, MissingMapError
from pipelines.scenes import gpkg, maps

VEGAS = "us-nv-las-vegas-strip"
EGO = (664618.6026, 3997650.9845)  # rear axle of scene 3117be3416acbba3
NINE = ["LANE", "LANE_CONNECTOR", "ROADBLOCK", "ROADBLOCK_CONNECTOR", "INTERSECTION", "STOP_LINE", "CROSSWALK",
        "WALKWAYS", "CARPARK_AREA"]


@pytest.fixture(scope="module")
def vmap(fixture_root) -> maps.NuPlanMap:
    return maps.load_map(fixture_root / "maps", VEGAS)


@pytest.fixture(scope="module")
def layout(fixture_root) -> dict:
    return json.loads((fixture_root / "maps" / "layout.json").read_text())


def to_global(layout: dict, x: float, y: float) -> tuple[float, float]:
    a = layout["cities"][VEGAS]["affine"]
    return a[0] * x + a[1] * y + a[4], a[2] * x + a[3] * y + a[5]


def brute_force_proximal(m: maps.NuPlanMap, layer: str, x: float, y: float, r: float) -> list[str]:
    t = m.layer(layer)
    hit = shapely.intersects(t.geometries, shapely.box(x - r, y - r, x + r, y + r))
    return t.fids[hit].tolist()


def test_proximal_counts_as_upstream(vmap, layout):
    # The devkit's 60 m query point of nuplan-formats.md section 9 is on lane 2001, 60 m before the junction
    # (local (-60, -1.75)); at the scene ego the 60 m square reaches no junction object.
    x, y = to_global(layout, -60.0, -1.75)
    got = vmap.proximal(NINE, x, y, 60.0)
    assert [len(got[k]) for k in NINE] == [15, 16, 8, 12, 1, 1, 1, 1, 1]
    assert "2008" not in got["LANE"].tolist()
    # the metric-cache radius around the scene ego covers the whole fixture road
    wide = vmap.proximal(NINE, *EGO, 100.0)
    assert [len(wide[k]) for k in NINE] == [16, 16, 8, 12, 1, 1, 1, 1, 1]
    for (px, py, r) in [(x, y, 60.0), (*EGO, 60.0), (*EGO, 80.0), (*EGO, 5.0)]:
        res = vmap.proximal(NINE, px, py, r)
        for k in NINE:
            assert res[k].tolist() == brute_force_proximal(vmap, k, px, py, r), (k, r)


def test_proximal_lane_connector_uses_baseline_geometry(vmap):
    # the lane_connectors layer is the LINESTRING; a square touching only a connector polygon edge finds nothing
    lc = vmap.layer("lane_connectors")
    assert lc.geometry_type == "LINESTRING"
    poly = vmap.lane_connector("4001").polygon
    line = vmap.lane_connector("4001").baseline
    edge_pt = shapely.get_coordinates(poly.exterior)[0]
    assert line.distance(shapely.Point(edge_pt)) > 1.0
    res = vmap.proximal(["lane_connectors", "gen_lane_connectors_scaled_width_polygons"], *edge_pt, 0.05)
    assert "4001" not in res["lane_connectors"].tolist()
    assert len(res["gen_lane_connectors_scaled_width_polygons"]) >= 1


def test_lane_2001(vmap):
    lane = vmap.lane("2001")
    assert lane.baseline.length == pytest.approx(200.0, abs=1e-6)
    assert lane.discrete_path.shape == (201, 3)
    assert lane.discrete_path[0, 2] == pytest.approx(np.pi / 6, abs=1e-9)
    assert lane.discrete_path[-1, 2] == lane.discrete_path[-2, 2]
    assert lane.outgoing_ids == ("4001", "4003") and lane.incoming_ids == ()
    assert (lane.left_neighbor_id, lane.right_neighbor_id) == (None, "2002")
    assert vmap.lane("2002").left_neighbor_id == "2001"
    assert lane.speed_limit_mps == pytest.approx(13.4112)
    assert lane.roadblock_id == "1001" and lane.lane_index == 0
    assert lane.left_boundary is not None and lane.left_boundary.length == pytest.approx(200.0, abs=1e-6)
    assert vmap.lane(2001) is lane  # cached, int ids accepted
    assert vmap.lane("2009").speed_limit_mps is None  # NULL speed limit


def test_connectors(vmap):
    c = vmap.lane_connector("4001")
    assert c.incoming_ids == ("2001",) and c.outgoing_ids == ("2007",)
    assert c.length_m == pytest.approx(20.0, abs=1e-6)
    assert c.has_traffic_light and c.stop_line_ids == ("6001",)
    assert vmap.stop_line("6001").stop_line_type == "TRAFFIC_LIGHT"
    assert c.roadblock_connector_id == "3001" and c.polygon.geom_type == "Polygon"
    c2 = vmap.lane_connector("4002")
    assert not c2.has_traffic_light and c2.stop_line_ids == ()
    left = vmap.lane_connector("4003")
    assert left.discrete_path[0, 2] == pytest.approx(0.545, abs=1e-3)
    assert left.discrete_path[-1, 2] == pytest.approx(2.073, abs=1e-3)
    assert left.length_m == pytest.approx(18.46, abs=1e-2)
    assert isinstance(vmap.get_edge("4003"), maps.LaneConnector) and isinstance(vmap.get_edge("2001"), maps.Lane)


def test_roadblocks(vmap):
    rb = vmap.roadblock("1001")
    assert rb.interior_ids == ("2001", "2002") and rb.outgoing_ids == ("3001", "3002", "3003")
    assert rb.incoming_ids == ()
    assert vmap.roadblock("1004").incoming_ids == ("3001", "3008", "3012")
    rbc = vmap.roadblock_connector("3001")
    assert rbc.interior_ids == ("4001", "4002")
    assert rbc.incoming_ids == ("1001",) and rbc.outgoing_ids == ("1004",) and rbc.intersection_id == "5001"


def test_lookup_of_absent_ids(vmap):
    assert vmap.get_map_object("ROADBLOCK", "3001") is None  # a connector id is no roadblock (route lookup order)
    assert vmap.get_map_object("ROADBLOCK_CONNECTOR", "3001").id == "3001"
    with pytest.raises(KeyError):
        vmap.lane("999999")


def test_point_queries(vmap, layout):
    # a point inside exactly connectors 4001, 4003 and 4010 (as the devkit's point query found)
    polys = {f: vmap.lane_connector(f).polygon for f in vmap.layer("lane_connectors").fids}
    region = polys["4001"].intersection(polys["4003"]).intersection(polys["4010"])
    for f, p in polys.items():
        if f not in ("4001", "4003", "4010"):
            region = region.difference(p)
    pt = region.representative_point()
    assert vmap.objects_containing("LANE_CONNECTOR", pt.x, pt.y).tolist() == ["4001", "4003", "4010"]
    assert vmap.objects_containing("INTERSECTION", pt.x, pt.y).tolist() == ["5001"]
    x, y = to_global(layout, -100.0, -1.75)  # middle of lane 2001
    assert vmap.objects_containing("LANE", x, y).tolist() == ["2001"]
    assert vmap.objects_containing("ROADBLOCK", x, y).tolist() == ["1001"]
    assert vmap.is_in_layer("LANE", x, y) and vmap.is_in_layer("DRIVABLE_AREA", x, y)
    assert not vmap.is_in_layer("LANE_CONNECTOR", pt.x, pt.y)  # LINESTRING layer, as in the devkit
    carpark = vmap.polygon("CARPARK_AREA", "8001").representative_point()
    assert vmap.is_in_layer("DRIVABLE_AREA", carpark.x, carpark.y)
    off = to_global(layout, -100.0, -40.0)
    assert not vmap.is_in_layer("DRIVABLE_AREA", *off)
    fid, dist = vmap.nearest("ROADBLOCK", *off)
    assert fid is not None and dist > 0


def test_every_city_loads(fixture_root):
    for city in maps.LOCATIONS:
        m = maps.load_map(fixture_root / "maps", city)
        assert m.epsg == maps.CITY_EPSG[city]
        assert len(m.layer("lane_connectors")) >= 0


def test_load_once_per_process(fixture_root, vmap):
    assert maps.load_map(str(fixture_root / "maps"), VEGAS) is vmap
    assert pickle.loads(pickle.dumps(vmap)) is vmap  # workers re-resolve through the cache


def test_env_var_root(fixture_root, monkeypatch):
    monkeypatch.setenv("NUPLAN_MAPS_ROOT", str(fixture_root / "maps"))
    assert maps.map_path(None, VEGAS) == fixture_root / "maps" / VEGAS / "9.15.1915" / "map.gpkg"
    monkeypatch.delenv("NUPLAN_MAPS_ROOT")
    with pytest.raises(MissingMapError, match="NUPLAN_MAPS_ROOT"):
        maps.load_map(None, VEGAS)


def test_missing_map_message(tmp_path, fixture_root):
    (tmp_path / "nuplan-maps-v1.0.json").write_text(
        (fixture_root / "maps" / "nuplan-maps-v1.0.json").read_text())
    with pytest.raises(MissingMapError) as err:
        maps.load_map(tmp_path, "us-ma-boston")
    text = str(err.value)
    assert "us-ma-boston" in text and str(tmp_path / "us-ma-boston" / "9.12.1817" / "map.gpkg") in text
    assert "NUPLAN_MAPS_ROOT" in text and "--maps-root" in text
    with pytest.raises(MissingMapError, match="nuplan-maps-v1.0.json"):
        maps.map_path(tmp_path / "empty", "sg-one-north")


def test_unknown_location_lists_the_four():
    with pytest.raises(ConfigError) as err:
        maps.load_map("/nowhere", "las_vegas")
    for city in maps.LOCATIONS:
        assert city in str(err.value)


# --- writing a map root -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def written_root(fixture_root, tmp_path_factory):
    src = fixture_root / "maps" / VEGAS / "9.15.1915" / "map.gpkg"
    layers = {n: gpkg.read_layer(src, n) for n in gpkg.list_layers(src)}
    root = tmp_path_factory.mktemp("maproot")
    maps.write_map_root(root, {VEGAS: layers})
    return root


def test_written_root_answers_like_fixture(written_root, vmap, layout):
    m = maps.load_map(written_root, VEGAS)
    assert m is not vmap
    x, y = to_global(layout, -60.0, -1.75)
    a, b = m.proximal(NINE, x, y, 60.0), vmap.proximal(NINE, x, y, 60.0)
    assert all(a[k].tolist() == b[k].tolist() for k in NINE)
    assert m.lane("2001").outgoing_ids == ("4001", "4003")
    assert m.roadblock_connector("3001").intersection_id == "5001"


def test_written_root_layout(written_root):
    versions = json.loads((written_root / "nuplan-maps-v1.0.json").read_text())
    assert set(versions) == set(maps.LOCATIONS)
    for city in maps.LOCATIONS:
        assert versions[city]["version"] == maps.CITY_MAP_VERSIONS[city]
        path = written_root / city / versions[city]["version"] / "map.gpkg"
        assert "lane_connectors" in gpkg.list_layers(path)
        assert gpkg.read_meta(path)["projectedCoordSystem"] == f"EPSG:{maps.CITY_EPSG[city]}"
    assert versions["us-ma-boston"]["layers"] == {}  # minimal map: no raster
    assert len(maps.load_map(written_root, "us-ma-boston").layer("LANE")) == 0
    pyogrio = pytest.importorskip("pyogrio")
    names = {str(n) for n, _ in pyogrio.list_layers(written_root / "sg-one-north" / "9.17.1964" / "map.gpkg")}
    assert {"meta", "lane_connectors", "lanes_polygons", "road_segments"} <= names


def test_written_raster(written_root, layout, vmap):
    entry = json.loads((written_root / "nuplan-maps-v1.0.json").read_text())[VEGAS]["layers"]["drivable_area"]
    data = np.load(written_root / VEGAS / "9.15.1915" / "drivable_area.npy.npz")["data"]
    assert data.dtype == np.uint8 and list(data.shape) == entry["shape"] and set(np.unique(data)) == {0, 1}
    t = np.array(entry["transform_matrix"])
    assert 1.0 / t[0, 0] == pytest.approx(0.5)

    def pixel(x, y):
        col, row = (t @ np.array([x, y, 0.0, 1.0]))[:2]
        return data[int(row), int(col)]

    assert pixel(*to_global(layout, -100.0, -1.75)) == 1
    assert pixel(*to_global(layout, 0.0, 0.0)) == 1
    assert pixel(*to_global(layout, -100.0, -40.0)) == 0
    cp = vmap.polygon("CARPARK_AREA", "8001").representative_point()
    assert pixel(cp.x, cp.y) == 1


def test_check_map_layers_catches_pitfalls(fixture_root, tmp_path):
    src = fixture_root / "maps" / VEGAS / "9.15.1915" / "map.gpkg"
    layers = {n: gpkg.read_layer(src, n) for n in gpkg.list_layers(src)}
    assert maps.check_map_layers(layers) == []
    lanes = layers["lanes_polygons"]
    bad_fid = lanes.columns["lane_fid"].copy()
    bad_fid[0] += 1
    broken = dict(layers, lanes_polygons=gpkg.VectorLayer(
        lanes.name, lanes.geometry_type, lanes.fids, lanes.geometries, dict(lanes.columns, lane_fid=bad_fid)))
    lc = layers["lane_connectors"]
    stops = lc.columns["traffic_light_stop_line_fids"].copy()
    stops[1] = None
    broken["lane_connectors"] = gpkg.VectorLayer(lc.name, lc.geometry_type, lc.fids, lc.geometries,
                                                 dict(lc.columns, traffic_light_stop_line_fids=stops))
    bl = layers["baseline_paths"]
    keep = bl.columns["lane_fid"] != 2005
    broken["baseline_paths"] = gpkg.VectorLayer(bl.name, bl.geometry_type, bl.fids[keep], bl.geometries[keep],
                                                {c: v[keep] for c, v in bl.columns.items()})
    problems = " ".join(maps.check_map_layers(broken))
    assert "lane_fid" in problems and "NULL" in problems and "2005" in problems
    with pytest.raises(ConfigError):
        maps.write_map_root(tmp_path / "never-written", {VEGAS: broken})
    assert not (tmp_path / "never-written").exists()
