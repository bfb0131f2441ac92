"""Fast exact geometry of the scorer: SAT rectangle tests and grid point-to-polyline distances vs shapely."""
import numpy as np
import shapely
from hypothesis import given, settings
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
