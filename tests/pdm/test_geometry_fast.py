"""Fast exact geometry of the scorer: SAT rectangle tests and grid point-to-polyline distances vs shapely."""
import numpy as np
import shapely
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from pipelines.pdm.metrics import (box_corners, build_segment_grid, corner_bounds, points_near_polyline,
                                   polygons_from_corners, rectangles_intersect)


def _boxes(rng, n, spread=5.0):
    c = rng.uniform(-spread, spread, (n, 2)) + [664_000.0, 3_997_000.0]  # UTM-sized coordinates
    h = rng.uniform(-4, 4, n)
    dims = np.stack([rng.uniform(0.3, 5, n), rng.uniform(0.3, 3, n)], -1)
    return box_corners(np.concatenate([c, h[:, None], dims], 1))


def test_rectangles_intersect_equals_shapely_random_and_touching():
    rng = np.random.default_rng(0)
    a, b = _boxes(rng, 4000), _boxes(rng, 4000)
    a[:50] = b[:50]  # identical
    # axis-aligned boxes that touch exactly along an edge or at a corner, or are 1e-9 apart
    ax = box_corners(np.array([[10.0, 0.0, 0.0, 2.0, 2.0]] * 3))
    bx = box_corners(np.array([[12.0, 0.0, 0.0, 2.0, 2.0], [12.0, 2.0, 0.0, 2.0, 2.0],
                               [12.0 + 1e-9, 0.0, 0.0, 2.0, 2.0]]))
    a, b = np.concatenate([a, ax]), np.concatenate([b, bx])
    ours = rectangles_intersect(a, b)
    ref = shapely.intersects(polygons_from_corners(a), polygons_from_corners(b))
    assert (ours == ref).all()
    assert ours[-3] and ours[-2] and not ours[-1]
    assert 0.05 < ref.mean() < 0.95  # both outcomes exercised


@settings(max_examples=60, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-np.pi, np.pi), st.floats(-np.pi, np.pi))
def test_rectangles_intersect_property(dx, dy, ha, hb):
    a = box_corners(np.array([[0.0, 0.0, ha, 4.0, 2.0]]))
    b = box_corners(np.array([[dx, dy, hb, 3.0, 1.5]]))
    ref = shapely.intersects(polygons_from_corners(a), polygons_from_corners(b))
    assert rectangles_intersect(a, b)[0] == ref[0]


def test_corner_bounds_match_shapely_bounds():
    rng = np.random.default_rng(1)
    c = _boxes(rng, 100)
    lo, hi = corner_bounds(c)
    np.testing.assert_array_equal(np.concatenate([lo, hi], 1), shapely.bounds(polygons_from_corners(c)))


def test_points_near_polyline_equals_dwithin_including_borderline():
    rng = np.random.default_rng(2)
    s = np.linspace(0, 120, 121)
    v = np.stack([664_500.0 + s * np.cos(0.5), 3_997_600.0 + s * np.sin(0.5) + 3 * np.sin(s / 15)], -1)
    v = np.concatenate([v[:40], v[39:40], v[40:]])  # a zero-length segment
    line = shapely.linestrings(v)
    shapely.prepare(line)
    grid = build_segment_grid(v, 0.5)
    seg = rng.integers(0, len(v) - 1, 6000)
    base = v[seg] + rng.uniform(0, 1, 6000)[:, None] * (v[seg + 1] - v[seg])
    d = v[seg + 1] - v[seg]
    nrm = np.stack([-d[:, 1], d[:, 0]], 1) / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    off = rng.choice([0.5, 0.5 + 1e-9, 0.5 - 1e-9, 0.49, 0.51, 0.0, 2.0, -0.5], 6000)
    pts = np.concatenate([base + nrm * off[:, None], v + [0.5, 0.0], v + [0.0, -0.5],  # at vertices too
                          rng.uniform(v.min(0) - 5, v.max(0) + 5, (6000, 2))])
    ours = points_near_polyline(pts, line, grid)
    ref = shapely.dwithin(line, shapely.points(pts), 0.5)
    assert (ours == ref).all()
    assert 0.1 < ref.mean() < 0.9


# --------------------------------------------------------------------------------------------------
# point-in-polygon raster (strict interior, shapely contains_xy semantics)
# --------------------------------------------------------------------------------------------------

from pipelines.pdm.metrics import (_PIP_IN, _PIP_OUT, _PIP_UNSURE, build_polygon_raster,  # noqa: E402
                                   raster_state, strict_contains_xy)

_OFF = np.array([664_000.0, 3_997_000.0])  # UTM-sized; dyadic offsets keep vertices / midpoints exact


def _star(rng, n, r0, r1, centre):
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    rad = rng.uniform(r0, r1, n)
    v = np.stack([np.cos(ang) * rad, np.sin(ang) * rad], -1)
    return np.round(v * 8) / 8 + centre  # on a 1/8 m lattice: collinear / axis-parallel edges, shared y values


def _queries(rng, poly, n_random):
    b = shapely.bounds(poly)
    c = shapely.get_coordinates(shapely.get_rings(shapely.get_parts(poly)))
    mid = 0.5 * (c[:-1] + c[1:])  # exact edge midpoints on the lattice (and a few across ring joins)
    quarter = 0.75 * c[:-1] + 0.25 * c[1:]
    rnd = rng.uniform(b[:2] - 0.5, b[2:] + 0.5, (n_random, 2))
    lattice = np.round(rng.uniform(b[:2] - 0.5, b[2:] + 0.5, (n_random, 2)) * 8) / 8  # on vertices' lattice
    return np.concatenate([c, mid, quarter, rnd, lattice])


def _check(poly, xy, cell_m):
    shapely.prepare(poly)
    r = build_polygon_raster(poly, cell_m)
    assert r is not None
    ref = shapely.contains_xy(poly, xy[:, 0], xy[:, 1])
    ours = strict_contains_xy(poly, xy[:, 0], xy[:, 1], r)
    assert (ours == ref).all()
    st = raster_state(r, xy[:, 0], xy[:, 1])
    assert ((st == _PIP_IN) <= ref).all() and ((st == _PIP_OUT) <= ~ref).all()
    return st


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(3, 40), st.sampled_from([0.125, 0.25, 0.3, 1.0]),
       st.booleans())
def test_strict_contains_xy_equals_shapely_on_random_polygons(seed, n, cell_m, hole):
    rng = np.random.default_rng(seed)
    shell = _star(rng, n, 4.0, 12.0, _OFF)
    holes = [_star(rng, 6, 0.5, 2.0, _OFF)] if hole else []
    poly = shapely.make_valid(shapely.Polygon(shell, holes))  # may become a MultiPolygon / collection
    if shapely.get_type_id(poly) not in (3, 6):
        poly = shapely.Polygon(shell).convex_hull
    assume(shapely.get_type_id(poly) == 3)  # three collinear lattice points have a segment as their hull
    _check(poly, _queries(rng, poly, 3000), cell_m)


def test_raster_classifies_most_cells_and_touching_polygons_exactly():
    rng = np.random.default_rng(3)
    # a curved lane-like polygon with many vertices, and two boxes sharing an edge (the shared edge is outside both)
    s = np.linspace(0, 100, 300)
    left = np.stack([s, 3 * np.sin(s / 20) + 1.75], -1) + _OFF
    right = np.stack([s, 3 * np.sin(s / 20) - 1.75], -1) + _OFF
    lane = shapely.Polygon(np.concatenate([left, right[::-1]]))
    xy = _queries(rng, lane, 20_000)
    st = _check(lane, xy, 0.25)
    assert (st == _PIP_UNSURE).mean() < 0.25 and (st == _PIP_IN).any() and (st == _PIP_OUT).any()
    a, b = shapely.box(*(_OFF - 5), *(_OFF + [0, 5])), shapely.box(*(_OFF - [0, 5]), *(_OFF + 5))
    edge = np.stack([np.full(50, _OFF[0]), _OFF[1] + np.linspace(-6, 6, 50)], -1)
    for p in (a, b):
        _check(p, np.concatenate([edge, _queries(rng, p, 500)]), 0.5)
        assert not strict_contains_xy(p, edge[:, 0], edge[:, 1], build_polygon_raster(p, 0.5)).any()


def test_raster_refuses_invalid_and_empty_geometry():
    bowtie = shapely.Polygon([(0, 0), (2, 2), (2, 0), (0, 2)])
    assert build_polygon_raster(bowtie) is None
    assert build_polygon_raster(shapely.Polygon()) is None
    assert build_polygon_raster(shapely.LineString([(0, 0), (1, 1)])) is None
