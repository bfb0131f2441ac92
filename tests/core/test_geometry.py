import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from pipelines.core.geometry import (absolute_to_relative_se2, global_to_local, local_to_global,
                                     quaternion_from_yaw, wrap_angle, yaw_from_quaternion)

finite = st.floats(-1e4, 1e4, allow_nan=False)
angles = st.floats(-10, 10, allow_nan=False)


def test_wrap_angle_range_and_pi():
    a = wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi, 0.1, -0.1 - 2 * np.pi]))
    assert np.allclose(a, [np.pi, np.pi, np.pi, 0.1, -0.1])
    assert np.all((a > -np.pi) & (a <= np.pi))


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (5, 3), elements=finite), st.tuples(finite, finite, angles))
def test_local_global_round_trip(poses, origin):
    poses[:, 2] = wrap_angle(poses[:, 2])
    origin = np.array(origin)
    back = global_to_local(local_to_global(poses, origin), origin)
    assert np.allclose(back[:, :2], poses[:, :2], atol=1e-6)
    assert np.allclose(np.cos(back[:, 2] - poses[:, 2]), 1.0, atol=1e-9)


def test_origin_maps_to_zero():
    origin = np.array([664618.6, 3997650.98, 0.5236])
    out = global_to_local(origin[None], origin)
    assert np.allclose(out, 0.0)


@settings(max_examples=60, deadline=None)
@given(angles)
def test_quaternion_yaw_round_trip(yaw):
    assert np.isclose(np.cos(yaw_from_quaternion(quaternion_from_yaw(yaw)) - yaw), 1.0)


def test_known_quaternion_yaw():
    # fixture log frame: (0.96592583, 0, 0, 0.25881905) is a 30 degree yaw
    assert np.isclose(yaw_from_quaternion(np.array([0.96592583, 0, 0, 0.25881905])), np.deg2rad(30), atol=1e-7)


# --------------------------------------------------------------------------------- NAVSIM's bits
# References written from the upstream definitions, one frame / one scene at a time, in float64 numpy
# scalars (the types upstream computes with):
# - pyquaternion 0.9.9 `Quaternion(w, x, y, z).yaw_pitch_roll[0]`: q = array of the 4 floats; `_normalise`
#   divides q by sqrt(q . q) unless |1 - q . q| < 1e-14 (or the norm is 0); yaw = arctan2(2 (q0 q3 - q1 q2),
#   1 - 2 (q2 ** 2 + q3 ** 2)) with numpy scalar `**`;
# - NAVSIM `convert_absolute_to_relative_se2_array(origin, poses)`: d = poses - origin; R = [[cos t, -sin t],
#   [sin t, cos t]] with t = -heading0; d[:, :2] = d[:, :2] @ R.T; d[:, 2] = arctan2(sin d2, cos d2).
#   The rotation stays a (n, 2) @ (2, 2) matrix product, not a scalar multiply-add: BLAS fuses it (on this
#   machine's OpenBLAS about a quarter of the values differ in the last bit from c dx + s dy).
PYQ_TOL = 1e-14


def reference_yaw(q_wxyz) -> float:
    q = np.array([float(v) for v in q_wxyz])
    if not abs(1.0 - np.dot(q, q)) < PYQ_TOL:
        n = math.sqrt(np.dot(q, q))
        if n > 0:
            q = q / n
    return np.arctan2(2 * (q[0] * q[3] - q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))


def reference_relative(poses, origin) -> np.ndarray:
    t = -origin[2]
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    rel = np.array(poses, dtype=np.float64) - np.array([[origin[0], origin[1], origin[2]]])
    rel[:, :2] = rel[:, :2] @ rot.T
    for i in range(len(rel)):
        rel[i, 2] = np.arctan2(np.sin(rel[i, 2]), np.cos(rel[i, 2]))
    return rel


def _quaternions(rng, n):
    """Unit quaternions: tilted (any roll and pitch), near-level (roll, pitch < 0.05 rad) and yaw-only."""
    tilted = rng.normal(size=(n, 4))
    level = np.concatenate([rng.normal(size=(n, 1)), rng.normal(0, 0.02, (n, 2)), rng.normal(size=(n, 1))], 1)
    yaw = rng.uniform(-4, 4, n)
    flat = np.stack([np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)], 1)
    q = np.concatenate([tilted, level, flat])
    return q / np.linalg.norm(q, axis=1, keepdims=True)


@pytest.mark.parametrize("norm_error", [0.0, 1e-15, -1e-15, 5e-15, 1e-10, -1e-10, 2.0])
def test_yaw_from_quaternion_is_pyquaternions_to_the_bit(norm_error):
    rng = np.random.default_rng(7)
    q = _quaternions(rng, 700) * (1.0 + norm_error)       # |q|^2 off 1 below and above pyquaternion's 1e-14
    ours = yaw_from_quaternion(q)
    assert np.array_equal(ours, [reference_yaw(r) for r in q])
    # the batch shape is kept and every row is its own: (a, b, 4) == row by row
    assert np.array_equal(yaw_from_quaternion(q[:2100].reshape(3, 700, 4)), ours[:2100].reshape(3, 700))
    assert np.array_equal([yaw_from_quaternion(r) for r in q[:50]], ours[:50])


def test_yaw_from_quaternion_keeps_pyquaternions_formula_and_edge_cases():
    # pyquaternion's yaw has `- x y`: a tilted quaternion's yaw is not the textbook atan2(2(wz + xy), ...)
    q = np.array([0.9, 0.2, 0.3, 0.25])
    q = q / np.linalg.norm(q)
    w, x, y, z = q
    assert abs(yaw_from_quaternion(q) - np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))) > 0.1
    # a zero quaternion is left as it is (yaw 0), a NaN one gives NaN
    assert yaw_from_quaternion(np.zeros(4)) == reference_yaw(np.zeros(4)) == 0.0
    assert np.isnan(yaw_from_quaternion(np.array([np.nan, 0.0, 0.0, 1.0])))
    assert np.array_equal(yaw_from_quaternion(np.zeros((0, 4))), np.zeros(0))


def test_yaw_from_quaternion_normalises_only_past_pyquaternions_tolerance():
    """|q|^2 off 1 by 2e-15: used as it is; by 2e-10: divided by the norm. Dividing always (what the code did
    before) changes the yaw's last bit for some of these."""
    def raw(q):       # the yaw formula without the normalisation step
        return np.array([np.arctan2(2 * (r[0] * r[3] - r[1] * r[2]), 1 - 2 * (r[2] ** 2 + r[3] ** 2)) for r in q])

    q = _quaternions(np.random.default_rng(5), 700)
    near, off = q * (1 + 1e-15), q * (1 + 1e-10)
    normalised = lambda a: a / np.linalg.norm(a, axis=1, keepdims=True)
    assert np.array_equal(yaw_from_quaternion(near), raw(near))
    assert not np.array_equal(yaw_from_quaternion(near), raw(normalised(near)))
    assert np.array_equal(yaw_from_quaternion(off), raw(off / np.sqrt([np.dot(r, r) for r in off])[:, None]))
    assert not np.array_equal(yaw_from_quaternion(off), raw(off))


def test_yaw_from_quaternion_squares_as_libm_pow_does():
    """pyquaternion squares with numpy's scalar `**` (libm pow), which is not v * v for every v: find values
    where the two differ and check the yaw follows pow."""
    rng = np.random.default_rng(3)
    v = rng.uniform(-1, 1, 200_000)
    differ = v[np.array([np.float64(a) ** 2 != a * a for a in v])]
    if len(differ) == 0:
        pytest.skip("this libm's pow(v, 2) is v * v for every sampled value")
    q = np.stack([np.sqrt(np.clip(1 - differ ** 2, 0, None)), np.zeros_like(differ), np.zeros_like(differ), differ], 1)
    assert np.array_equal(yaw_from_quaternion(q), [reference_yaw(r) for r in q])


def test_yaw_from_quaternion_equals_pyquaternion():
    pyquaternion = pytest.importorskip("pyquaternion")
    rng = np.random.default_rng(11)
    for err in (0.0, 1e-15, 1e-10):
        q = _quaternions(rng, 300) * (1.0 + err)
        assert np.array_equal(yaw_from_quaternion(q), [pyquaternion.Quaternion(*r).yaw_pitch_roll[0] for r in q])


def _scenes(rng, w, n):
    """w origins at UTM-sized coordinates and n poses each within 100 m, headings anywhere (some past +-pi)."""
    origin = np.stack([rng.uniform(3e5, 7e5, w), rng.uniform(3e6, 5e6, w), rng.uniform(-np.pi, np.pi, w)], 1)
    offset = np.concatenate([rng.normal(0, 40, (w, n, 2)), rng.uniform(-7, 7, (w, n, 1))], -1)
    return origin[:, None, :] + offset, origin


@pytest.mark.parametrize("n", [1, 2, 4, 8, 10])
def test_absolute_to_relative_se2_is_navsims_to_the_bit(n):
    rng = np.random.default_rng(n)
    poses, origin = _scenes(rng, 300, n)
    ref = np.stack([reference_relative(p, o) for p, o in zip(poses, origin)])
    assert np.array_equal(absolute_to_relative_se2(poses, origin), ref)              # batched over scenes
    assert np.array_equal(absolute_to_relative_se2(poses[5], origin[5]), ref[5])     # one scene
    assert np.array_equal(absolute_to_relative_se2(np.asfortranarray(poses), origin), ref)  # any memory layout


def test_absolute_to_relative_se2_is_global_to_local_to_rounding():
    rng = np.random.default_rng(0)
    poses, origin = _scenes(rng, 200, 8)
    ours, other = absolute_to_relative_se2(poses, origin), global_to_local(poses, origin)
    assert np.allclose(ours[..., :2], other[..., :2], rtol=0, atol=1e-9)
    assert np.allclose(np.cos(ours[..., 2] - other[..., 2]), 1.0, rtol=0, atol=1e-15)
    assert np.all(np.abs(ours[..., 2]) <= np.pi)
    assert np.array_equal(absolute_to_relative_se2(origin[:, None], origin), np.zeros((200, 1, 3)))
