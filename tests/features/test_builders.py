"""Feature and target builders against hand-computed answers (and NumPy's histogramdd, NAVSIM's formula)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from pipelines.core.errors import DataFormatError
from pipelines.features import builders as b
from pipelines.features.config import FeatureConfig
from pipelines.scenes.model import Annotations

CFG = FeatureConfig()


def _anns(rows, names):
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
    n = len(rows)
    return Annotations(rows, np.asarray(names), np.zeros((n, 3)), np.asarray(["i"] * n), np.asarray(["t"] * n))


def test_lidar_histogram_known_counts_edges_and_height_filter():
    pts = np.array([[0.1, 0.1, 1.0]] * 7 + [[-32.0, -32.0, 1.0], [32.0, 32.0, 1.0], [31.99, 0.0, 1.0],
                                            [5.0, 5.0, 0.2], [5.0, 5.0, 100.0], [5.0, 5.0, 0.21], [40.0, 0.0, 1.0]],
                   dtype=np.float32).T
    h = b.lidar_histogram(pts)
    assert h.dtype == np.uint8 and h.shape == (256, 256)
    assert h[128, 128] == 5  # 7 points clipped at 5
    assert h[0, 0] == 1 and h[255, 255] == 1 and h[255, 128] == 1  # the top edge is closed, as histogramdd's
    assert h[148, 148] == 1  # only z = 0.21 of the three at (5, 5): z > 0.2 and z < 100
    assert h.sum() == 5 + 4


def test_lidar_histogram_equals_numpy_histogramdd_and_navsim_values():
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform(-40, 40, (2, 20000)), rng.uniform(-1, 3, (1, 20000))]).astype(np.float32)
    pts[:2, :500] = np.round(pts[:2, :500] * 4) / 4  # many points exactly on bin edges
    above = pts[:, (pts[2] < 100) & (pts[2] > np.float32(0.2))]
    edges = np.linspace(-32, 32, 257)
    ref = np.histogramdd(above[:2].T, bins=(edges, edges))[0]
    ref[ref > 5] = 5
    counts = b.lidar_histogram(pts)
    assert np.array_equal(counts, ref)
    navsim = (ref / 5).astype(np.float32)
    assert np.array_equal(b.lidar_tensor_values()[counts], navsim)
    assert torch.equal(torch.from_numpy(counts).to(torch.float32) / 5.0, torch.from_numpy(navsim))


def test_camera_stitch_layout_and_rounding():
    l0 = np.zeros(b.RAW_CAMERA_SHAPE, np.uint8)
    f0 = np.full(b.RAW_CAMERA_SHAPE, 100, np.uint8)
    r0 = np.full(b.RAW_CAMERA_SHAPE, 200, np.uint8)
    f0[29, 0:4] = [[1, 1, 1], [2, 2, 2], [3, 3, 3], [4, 4, 4]]  # crop starts at row 28: output row 0 averages rows 29, 30
    out = b.stitch_cameras(l0, f0, r0)
    assert out.shape == (256, 1024, 3) and out.dtype == np.uint8
    assert (out[:, :272] == 0).all() and (out[:, 752:] == 200).all()  # 1088 / 4 = 272 columns per side camera
    assert (out[1:, 273:752] == 100).all()
    assert out[0, 272, 0] == (2 + 3 + 100 + 100 + 2) // 4  # columns 1, 2 of rows 29, 30: (sum + 2) >> 2
    with pytest.raises(DataFormatError, match="CAM_L0"):
        b.stitch_cameras(l0[:100], f0, r0)


def test_agent_targets_vehicles_in_range_nearest_first_padded():
    rows = [[10, 0, 0, 4, 2, 1.5, 0.3], [2, 1, 0, 5, 2, 1.5, -0.1], [32, 32, 0, 4, 2, 1.5, 0.0],
            [32.01, 0, 0, 4, 2, 1.5, 0], [1, 1, 0, 0.5, 0.5, 1.7, 0]]
    states, valid = b.agent_targets(_anns(rows, ["vehicle", "vehicle", "vehicle", "vehicle", "pedestrian"]))
    assert states.shape == (30, 5) and states.dtype == np.float32 and valid.sum() == 3
    np.testing.assert_array_equal(states[:3, :2], [[2, 1], [10, 0], [32, 32]])  # |x|, |y| <= 32 inclusive
    np.testing.assert_allclose(states[0], [2, 1, -0.1, 5, 2], rtol=1e-6)  # (x, y, heading, length, width)
    assert not states[3:].any() and not valid[3:].any()
    many = [[i + 1.0, 0, 0, 4, 2, 1.5, 0] for i in range(31)][::-1]
    s2, v2 = b.agent_targets(_anns(many, ["vehicle"] * 31))
    assert v2.all() and np.array_equal(s2[:, 0], np.arange(1, 31, dtype=np.float32))


def test_box_at_known_pose_lands_on_known_pixels():
    base = np.zeros((256, 128), np.uint8)
    boxes = {5: np.array([[10.0, 0.0, 0.0, 4.0, 2.0]]), 6: np.array([[5.0, -8.0, np.pi / 2, 1.0, 1.0]])}
    bev = b.bev_semantic_map(base, boxes, np.zeros(3))
    expect = np.zeros((128, 256), np.uint8)
    expect[32:49, 124:133] = 5  # x in [8, 12] m -> rows 32..48; y in [-1, 1] m -> columns 124..132
    expect[18:23, 94:99] = 6  # x in [4.5, 5.5], y in [-8.5, -7.5]: truncation toward zero -> 18..22, 94..98
    expect[0:9, 124:133] = 7  # the ego box, 4 m x 2 m centred on the rear axle: front half x in [0, 2] m
    assert np.array_equal(bev, expect)


def test_future_boxes_move_into_the_current_frame():
    anns = _anns([[0, 0, 0, 4, 2, 1.5, 0.0], [1, 0, 0, 4, 2, 1.5, 0.1]], ["vehicle", "vehicle"])
    moved = b.future_boxes_in_current_frame(anns, np.array([5.0, 1.0, np.pi / 2]))
    np.testing.assert_allclose(moved.boxes[:, :2], [[5, 1], [5, 2]], atol=1e-12)
    np.testing.assert_allclose(moved.boxes[:, 6], [np.pi / 2, np.pi / 2 + 0.1])
    assert np.array_equal(anns.boxes[:, 0], [0, 1])  # input untouched


def test_future_anchor_is_seeded_per_token_and_uniform():
    a = [b.sample_future_anchor(f"tok{i}", 256, 222) for i in range(4000)]
    assert a[:50] == [b.sample_future_anchor(f"tok{i}", 256, 222) for i in range(50)]
    assert a[:50] != [b.sample_future_anchor(f"tok{i}", 256, 223) for i in range(50)]
    counts = np.bincount(a, minlength=256)
    assert 0 <= min(a) and max(a) < 256 and counts.max() < 40  # ~15.6 expected per entry


def test_camera_stitch_identical_to_opencv_resize():
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(2)
    imgs = [rng.integers(0, 256, b.RAW_CAMERA_SHAPE, dtype=np.uint8) for _ in range(3)]
    stitched = np.concatenate([imgs[0][28:-28, 416:-416], imgs[1][28:-28], imgs[2][28:-28, 416:-416]], axis=1)
    assert np.array_equal(b.stitch_cameras(*imgs), cv2.resize(stitched, (1024, 256)))
