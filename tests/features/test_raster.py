"""The OpenCV-rule rasteriser: hand-made shapes with known pixels, laws (union, painting order), and OpenCV
itself as the reference when it is importable (NAVSIM pins opencv-python 4.9.0.80)."""
from __future__ import annotations

import numpy as np
import pytest

from pipelines.features.raster import fill_polygons, line_mask, paint_polygons, polygon_mask

H, W = 256, 128


def test_axis_aligned_square_fills_its_closed_pixel_box():
    m = polygon_mask([np.array([[10, 20], [14, 20], [14, 23], [10, 23]])], (H, W))
    expect = np.zeros((H, W), bool)
    expect[20:24, 10:15] = True  # boundary pixels included (edges are drawn)
    assert np.array_equal(m, expect)


def test_polygon_partly_outside_is_clipped_and_far_outside_is_empty():
    m = polygon_mask([np.array([[-50, -50], [5, -50], [5, 3], [-50, 3]])], (H, W))
    assert np.array_equal(np.argwhere(m).max(axis=0), [3, 5]) and m[0, 0] and m.sum() == 4 * 6
    assert not polygon_mask([np.array([[500, 500], [600, 500], [600, 600]])], (H, W)).any()


def test_thickness_two_horizontal_line_is_three_pixels_wide_with_plus_caps():
    m = line_mask([np.array([[10, 50], [30, 50]])], (H, W))
    rows = np.argwhere(m)[:, 0]
    assert set(rows.tolist()) == {49, 50, 51}
    assert m[50, 9] and m[50, 31] and not m[49, 9]  # the radius-1 caps reach one pixel beyond the ends


def test_union_of_separate_polygons_and_painting_order():
    rng = np.random.default_rng(0)
    polys = [(rng.uniform(0, 120, 2) + rng.normal(0, 25, (5, 2))).astype(np.int64) for _ in range(8)]
    labels = np.array([1, 1, 2, 2, 3, 4, 5, 5])
    union = polygon_mask(polys, (H, W))
    assert np.array_equal(union, np.any([polygon_mask([p], (H, W)) for p in polys], axis=0))
    seq = np.zeros((H, W), np.uint8)
    for p, lab in zip(polys, labels):
        seq[polygon_mask([p], (H, W))] = lab
    starts = np.r_[0, np.cumsum([len(p) for p in polys])]
    assert np.array_equal(paint_polygons(np.concatenate(polys), starts, labels, (H, W)), seq)
    assert not fill_polygons(np.zeros((0, 2)), np.zeros(1, np.int64), (H, W)).any()


def test_identical_to_opencv_on_random_shapes():
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(1)
    for _ in range(300):
        pts = (rng.uniform(-60, 300, 2) + rng.normal(0, rng.choice([10, 80, 300]), (rng.integers(3, 9), 2)))
        pts = pts.astype(np.int32)
        ref = np.zeros((H, W), np.uint8)
        cv2.fillPoly(ref, [pts.reshape(-1, 1, 2)], 255)
        assert np.array_equal(ref > 0, polygon_mask([pts], (H, W))), pts.tolist()
        line = (rng.uniform(-60, 300, 2) + np.cumsum(rng.normal(0, 30, (rng.integers(2, 6), 2)), 0)).astype(np.int32)
        ref = np.zeros((H, W), np.uint8)
        cv2.polylines(ref, [line.reshape(-1, 1, 2)], isClosed=False, color=255, thickness=2)
        assert np.array_equal(ref > 0, line_mask([line], (H, W))), line.tolist()
