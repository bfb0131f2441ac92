import numpy as np
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from pipelines.core.geometry import (global_to_local, local_to_global, quaternion_from_yaw, wrap_angle,
                                     yaw_from_quaternion)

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
