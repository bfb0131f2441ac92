"""GeoPackage reader/writer: fixture maps, round trips, an independent reader (pyogrio), CRS maths, bad files."""
from __future__ import annotations

import sqlite3
import struct

import numpy as np
import pytest
import shapely
from hypothesis import given, settings, strategies as st, HealthCheck

from pipelines.core.errors import ConfigError, DataFormatError, MissingDataError
from pipelines.scenes import gpkg
from pipelines.scenes.gpkg import LAYER_SCHEMAS, VectorLayer

CITIES = {"us-nv-las-vegas-strip": ("9.15.1915", 32611), "us-pa-pittsburgh-hazelwood": ("9.17.1937", 32617),
          "us-ma-boston": ("9.12.1817", 32619), "sg-one-north": ("9.17.1964", 32648)}
VEGAS = "us-nv-las-vegas-strip/9.15.1915/map.gpkg"


def read_all(path) -> dict[str, VectorLayer]:
    return {n: gpkg.read_layer(path, n) for n in gpkg.list_layers(path)}


def assert_column_equal(a: np.ndarray, b: np.ndarray, where: str) -> None:
    assert a.dtype == b.dtype, where
    if a.dtype == object:
        assert a.tolist() == b.tolist(), where
    else:
        np.testing.assert_array_equal(a, b, err_msg=where)  # NaN == NaN here


def assert_layers_equal(x: dict[str, VectorLayer], y: dict[str, VectorLayer], tol: float = 0.0) -> None:
    assert list(x) == list(y)
    for name in x:
        a, b = x[name], y[name]
        assert a.geometry_type == b.geometry_type, name
        np.testing.assert_array_equal(a.fids, b.fids, err_msg=name)
        assert list(a.columns) == list(b.columns), name
        for c in a.columns:
            assert_column_equal(a.columns[c], b.columns[c], f"{name}.{c}")
        if a.geometries is None:
            assert b.geometries is None
        else:
            assert all(shapely.equals_exact(a.geometries, b.geometries, tolerance=tol)), name


@pytest.fixture(scope="module")
def vegas_layers(fixture_root) -> dict[str, VectorLayer]:
    return read_all(fixture_root / "maps" / VEGAS)


def test_every_fixture_city_reads(fixture_root):
    for city, (version, epsg) in CITIES.items():
        path = fixture_root / "maps" / city / version / "map.gpkg"
        names = gpkg.list_layers(path)
        assert set(LAYER_SCHEMAS) <= set(names), city
        assert gpkg.parse_epsg(gpkg.read_meta(path)["projectedCoordSystem"]) == epsg
        layers = read_all(path)
        for name, (gtype, cols) in LAYER_SCHEMAS.items():
            assert layers[name].geometry_type == gtype, (city, name)
            assert list(layers[name].columns) == [c for c, _ in cols], (city, name)
        lanes = layers["lanes_polygons"]
        assert len(lanes) == 16 and lanes.fids.dtype == np.int64
        np.testing.assert_array_equal(lanes.columns["lane_fid"], lanes.fids)
        assert all(shapely.is_valid(lanes.geometries))


def test_fixture_null_conventions(vegas_layers):
    bl = vegas_layers["baseline_paths"]
    lane_fid = bl.columns["lane_fid"]
    assert lane_fid.dtype == np.float64  # INTEGER with NULLs -> float64/NaN, as pyogrio gives it
    assert np.isnan(lane_fid).sum() == 16 and np.isfinite(lane_fid).sum() == 16
    stops = vegas_layers["lane_connectors"].columns["traffic_light_stop_line_fids"]
    assert stops[0] == "6001" and set(stops[1:].tolist()) == {""}
    assert vegas_layers["intersections"].columns["is_mini"].dtype == bool
    assert vegas_layers["meta"].geometries is None and vegas_layers["meta"].geometry_type == ""


def test_fixture_round_trip(vegas_layers, tmp_path):
    out = gpkg.write_gpkg(tmp_path / "rt.gpkg", vegas_layers, epsg=32611)
    back = read_all(out)
    assert_layers_equal(vegas_layers, back)
    assert gpkg.read_meta(out)["generator"] == "mapgen/make_map.py (synthetic)"


def test_written_file_container(vegas_layers, tmp_path):
    out = gpkg.write_gpkg(tmp_path / "c.gpkg", vegas_layers, epsg=32611)
    con = sqlite3.connect(out)
    assert con.execute("PRAGMA application_id").fetchone()[0] == 0x47504B47
    assert con.execute("PRAGMA user_version").fetchone()[0] == 10300
    srs = {r[0] for r in con.execute("SELECT srs_id FROM gpkg_spatial_ref_sys")}
    assert srs == {-1, 0, 4326, 32611}
    row = con.execute("SELECT min_x, min_y, max_x, max_y, srs_id, data_type FROM gpkg_contents "
                      "WHERE table_name='lanes_polygons'").fetchone()
    np.testing.assert_allclose(row[:4], shapely.total_bounds(vegas_layers["lanes_polygons"].geometries))
    assert row[4:] == (32611, "features")
    blob = con.execute('SELECT geom FROM "lanes_polygons" ORDER BY fid LIMIT 1').fetchone()[0]
    con.close()
    magic, ver, flags, srs_id = struct.unpack("<2sBBi", blob[:8])
    assert (magic, ver, flags, srs_id) == (b"GP", 0, 0x03, 32611)
    env = struct.unpack("<4d", blob[8:40])
    b = vegas_layers["lanes_polygons"].geometries[0].bounds
    assert env == (b[0], b[2], b[1], b[3])  # minx, maxx, miny, maxy
    assert shapely.from_wkb(blob[40:]).equals(vegas_layers["lanes_polygons"].geometries[0])


def test_pyogrio_reads_written_file(vegas_layers, tmp_path):
    pyogrio = pytest.importorskip("pyogrio")
    from pyogrio import raw

    out = gpkg.write_gpkg(tmp_path / "p.gpkg", vegas_layers, epsg=32611)
    listed = {str(n): t for n, t in pyogrio.list_layers(out)}
    assert set(listed) == set(vegas_layers)
    assert listed["lanes_polygons"] == "Polygon" and listed["lane_connectors"] == "LineString"
    assert listed["traffic_lights"] == "Point" and listed["meta"] is None
    for name, layer in vegas_layers.items():
        meta, fids, geoms, fields = raw.read(out, layer=name, return_fids=True)
        np.testing.assert_array_equal(fids, layer.fids)
        assert list(meta["fields"]) == list(layer.columns)
        if layer.geometries is not None:
            assert meta["crs"] == "EPSG:32611"
            assert all(shapely.equals_exact(shapely.from_wkb(geoms), layer.geometries, tolerance=0.0)), name
        for col, values in zip(meta["fields"], fields):
            ours = layer.columns[col]
            if ours.dtype == object:
                assert [None if v is None else str(v) for v in values.tolist()] == ours.tolist(), (name, col)
            else:
                np.testing.assert_array_equal(np.asarray(values, dtype=np.float64), ours.astype(np.float64))
    try:
        import pandas  # noqa: F401
    except ImportError:
        return
    df = pyogrio.read_dataframe(out, layer="lanes_polygons", fid_as_index=True)
    assert df.index.tolist() == vegas_layers["lanes_polygons"].fids.tolist()


def test_wgs84_storage_is_projected_back(vegas_layers, tmp_path):
    out = gpkg.write_gpkg(tmp_path / "ll.gpkg", vegas_layers, epsg=32611, storage_epsg=4326)
    con = sqlite3.connect(out)
    assert {r[0] for r in con.execute("SELECT srs_id FROM gpkg_geometry_columns")} == {4326}
    con.close()
    back = read_all(out)
    assert_layers_equal(vegas_layers, back, tol=1e-6)  # metres
    raw_lonlat = shapely.from_wkb(sqlite3.connect(out).execute(
        'SELECT geom FROM "traffic_lights"').fetchone()[0][40:])
    assert -115.0 > raw_lonlat.x > -115.4 and 36.0 < raw_lonlat.y < 36.2  # the Las Vegas strip


def test_utm_against_known_values():
    # on the central meridian: easting 500 km, northing = k0 * meridian arc (WGS 84)
    xy = gpkg.lonlat_to_utm(np.array([[-117.0, 45.0], [-117.0, 90.0], [-117.0, 0.0]]), 32611)
    np.testing.assert_allclose(xy[:, 0], 500000.0, atol=1e-6)
    np.testing.assert_allclose(xy[:, 1], [0.9996 * 4984944.378, 0.9996 * 10001965.729, 0.0], atol=2e-3)
    south = gpkg.lonlat_to_utm(np.array([[105.0, -10.0]]), 32748)
    assert south[0, 1] == pytest.approx(10000000.0 - 0.9996 * 1105854.833, abs=2e-3)
    # symmetric about the central meridian and conformal scale at the equator edge
    e = gpkg.lonlat_to_utm(np.array([[-114.0, 36.0], [-120.0, 36.0]]), 32611)
    assert e[0, 0] - 500000.0 == pytest.approx(500000.0 - e[1, 0], abs=1e-6)
    assert e[0, 1] == pytest.approx(e[1, 1], abs=1e-6)


@settings(max_examples=50, deadline=None)
@given(st.floats(-3.5, 3.5), st.floats(-79.0, 83.0), st.sampled_from([32611, 32617, 32619, 32648, 32733]))
def test_utm_inverse_round_trip(dlon, lat, epsg):
    zone, north = gpkg.utm_zone(epsg)
    lon = -183.0 + 6.0 * zone + dlon
    lat = abs(lat) if north else -abs(lat)
    xy = gpkg.lonlat_to_utm(np.array([lon, lat]), epsg)
    back = gpkg.utm_to_lonlat(xy, epsg)
    np.testing.assert_allclose(back, [lon, lat], atol=1e-10)
    np.testing.assert_allclose(gpkg.lonlat_to_utm(back, epsg), xy, atol=1e-6)


def test_not_utm_is_refused():
    with pytest.raises(ConfigError, match="3857"):
        gpkg.utm_zone(3857)


# --- bad files --------------------------------------------------------------------------------------
def test_corrupt_file_names_the_file(tmp_path):
    bad = tmp_path / "garbage.gpkg"
    bad.write_bytes(b"\x00not a database at all" * 200)
    with pytest.raises(DataFormatError, match="garbage.gpkg"):
        gpkg.list_layers(bad)
    with pytest.raises(DataFormatError, match="garbage.gpkg"):
        gpkg.read_layer(bad, "lanes_polygons")


def test_sqlite_that_is_not_gpkg(tmp_path):
    p = tmp_path / "plain.sqlite"
    con = sqlite3.connect(p)
    con.execute("CREATE TABLE t (a INTEGER)")
    con.commit()
    con.close()
    with pytest.raises(DataFormatError, match="not a GeoPackage"):
        gpkg.read_layer(p, "t")


def test_truncated_file(vegas_layers, tmp_path):
    out = gpkg.write_gpkg(tmp_path / "t.gpkg", vegas_layers, epsg=32611)
    data = out.read_bytes()
    out.write_bytes(data[: len(data) // 3])
    with pytest.raises(DataFormatError, match="t.gpkg"):
        read_all(out)


def test_missing_layer_and_file(fixture_root, tmp_path):
    path = fixture_root / "maps" / VEGAS
    with pytest.raises(DataFormatError, match=r"'dubins_nodes'.*map\.gpkg"):
        gpkg.read_layer(path, "dubins_nodes")
    with pytest.raises(MissingDataError, match="nope.gpkg"):
        gpkg.read_layer(tmp_path / "nope.gpkg", "meta")


def test_undefined_srs_is_refused(tmp_path):
    layer = VectorLayer("walkways", "POLYGON", np.array([1]), np.array([shapely.box(0, 0, 1, 1)], dtype=object),
                        {"creator_id": np.array(["x"], dtype=object)})
    out = gpkg.write_gpkg(tmp_path / "u.gpkg", {"walkways": layer}, epsg=32611)
    con = sqlite3.connect(out)
    con.execute("UPDATE gpkg_geometry_columns SET srs_id = 0")
    con.commit()
    con.close()
    with pytest.raises(DataFormatError, match="srs_id 0"):
        gpkg.read_layer(out, "walkways")


def test_failed_write_leaves_nothing(tmp_path):
    good = VectorLayer("walkways", "POLYGON", np.array([1]), np.array([shapely.box(0, 0, 1, 1)], dtype=object), {})
    bad = VectorLayer("crosswalks", "POLYGON", np.array([1, 2]), np.array([shapely.box(0, 0, 1, 1)], dtype=object), {})
    target = tmp_path / "x.gpkg"
    with pytest.raises(ConfigError, match="crosswalks"):
        gpkg.write_gpkg(target, {"walkways": good, "crosswalks": bad}, epsg=32611)
    assert list(tmp_path.iterdir()) == []


# --- property: random layers round-trip -----------------------------------------------------------------
coord = st.floats(-500.0, 500.0, allow_nan=False)
polygons = st.lists(st.tuples(coord, coord), min_size=3, max_size=12).map(
    lambda pts: shapely.convex_hull(shapely.multipoints(np.array(pts) + [664700.0, 3997700.0])))


@st.composite
def random_layer(draw):
    n = draw(st.integers(0, 8))
    fids = draw(st.lists(st.integers(1, 10**9), min_size=n, max_size=n, unique=True))
    geoms = [draw(st.one_of(polygons, st.none())) for _ in range(n)]
    ints = draw(st.lists(st.one_of(st.none(), st.integers(-2**53, 2**53)), min_size=n, max_size=n))
    floats = draw(st.lists(st.one_of(st.none(), st.floats(allow_nan=False, allow_infinity=False)),
                           min_size=n, max_size=n))
    texts = draw(st.lists(st.one_of(st.none(), st.text(max_size=8)), min_size=n, max_size=n))
    bools = draw(st.lists(st.booleans(), min_size=n, max_size=n))
    if any(v is None for v in ints):  # INTEGER with NULLs reads back as float64/NaN
        int_col = np.array([np.nan if v is None else float(v) for v in ints], dtype=np.float64)
    else:
        int_col = np.array(ints, dtype=np.int64).reshape(n)
    text_col = np.empty(n, dtype=object)
    text_col[:] = texts
    columns = {
        "lane_fid": int_col,
        "speed_limit_mps": np.array([np.nan if v is None else v for v in floats], dtype=np.float64).reshape(n),
        "creator_id": text_col,
        "flag": np.array(bools, dtype=bool).reshape(n),
    }
    return VectorLayer("lanes_polygons", "POLYGON", np.array(fids, dtype=np.int64).reshape(n),
                       np.array(geoms + [None], dtype=object)[:n], columns)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(random_layer())
def test_random_layer_round_trip(tmp_path, layer):
    out = gpkg.write_gpkg(tmp_path / "h.gpkg", {"lanes_polygons": layer}, epsg=32611)
    back = gpkg.read_layer(out, "lanes_polygons")
    order = np.argsort(layer.fids)
    np.testing.assert_array_equal(back.fids, layer.fids[order])
    for c in layer.columns:
        assert_column_equal(layer.columns[c][order], back.columns[c], c)
    # schema columns that were not given come back as NULL
    assert np.all(np.isnan(back.columns["lane_group_fid"])) or len(layer) == 0
    assert back.columns["flag"].dtype == bool
    for g0, g1 in zip(layer.geometries[order], back.geometries):
        assert (g0 is None and g1 is None) or shapely.equals_exact(g0, g1, tolerance=0.0)
