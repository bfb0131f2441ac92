"""SE(2) geometry over arrays of any leading batch shape.

Conventions (NAVSIM's): metres and radians; a pose is (x, y, heading); heading is wrapped to
(-pi, pi]; the local frame has its origin at the ego rear axle, x forward and y left.

`global_to_local` / `local_to_global` are nuPlan's `absolute_to_relative_poses` and
`relative_to_absolute_poses` (restated, not copied), to rounding. Where NAVSIM's numbers must be matched to
the bit (the expert trajectory, the ego heading) two functions repeat upstream's floating-point operations
in upstream's order, vectorised:

- `yaw_from_quaternion`: pyquaternion 0.9.9 `Quaternion(*q).yaw_pitch_roll[0]`, NAVSIM's ego heading;
- `absolute_to_relative_se2`: NAVSIM's `convert_absolute_to_relative_se2_array`
  (navsim/planning/simulation/planner/pdm_planner/utils/pdm_geometry_utils.py, main @ 0a380a9), used by
  `Scene.get_future_trajectory` / `get_history_trajectory`.

Both reach the same BLAS and libm routines upstream reaches through numpy (a dot product, a 2x2 matrix
product, `pow`), so they agree with upstream run on the same machine and numpy, not just on this one.
"""
from __future__ import annotations

import numpy as np

TWO_PI = 2.0 * np.pi


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to (-pi, pi].

    Args:
        angle: (...) radians.
    Returns:
        (...) radians in (-pi, pi].
    """
    a = np.asarray(angle, dtype=np.float64)
    wrapped = np.mod(a + np.pi, TWO_PI) - np.pi  # [-pi, pi)
    return np.where(wrapped == -np.pi, np.pi, wrapped)


def normalize_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi] as atan2(sin, cos), the way nuPlan/PDM's `normalize_angle` does.

    Numerically not the same as `wrap_angle` in the last bits; code that reproduces PDM uses this one.

    Args:
        angle: (...) radians.
    Returns:
        (...) radians in [-pi, pi].
    """
    a = np.asarray(angle, dtype=np.float64)
    return np.arctan2(np.sin(a), np.cos(a))


def global_to_local(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Express global poses in the frame of `origin`.

    Args:
        poses: (..., n, 3) global (x, y, heading).
        origin: (..., 3) global pose of the local frame (broadcast against poses' leading dims).
    Returns:
        (..., n, 3) local (x, y, heading), heading wrapped to (-pi, pi].
    """
    poses = np.asarray(poses, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)[..., None, :]  # (..., 1, 3)
    dx = poses[..., 0] - origin[..., 0]
    dy = poses[..., 1] - origin[..., 1]
    c, s = np.cos(origin[..., 2]), np.sin(origin[..., 2])
    x = c * dx + s * dy
    y = -s * dx + c * dy
    h = wrap_angle(poses[..., 2] - origin[..., 2])
    return np.stack([x, y, h], axis=-1)


def absolute_to_relative_se2(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Express global poses in the frame of `origin`, bit for bit as NAVSIM's
    `convert_absolute_to_relative_se2_array` (the expert trajectory of `Scene.get_future_trajectory`).

    The same float64 operations as upstream, in its order, one origin per leading index:
    1. d = poses - origin (x, y and heading);
    2. theta = -heading0, R = [[cos theta, -sin theta], [sin theta, cos theta]], and (dx, dy) @ R.T as a
       numpy matrix product of the (n, 2) block with the transposed (2, 2) view (BLAS, which may fuse the
       multiply-add: `c dx + s dy` written out differs in the last bit), one product per leading index;
    3. heading = arctan2(sin d_h, cos d_h) (NAVSIM's `normalize_angle`, [-pi, pi], not `wrap_angle`).
    The result equals `global_to_local` to about 1e-9 m (UTM coordinates), not to the bit.

    Args:
        poses: (..., n, 3) global (x, y, heading).
        origin: (..., 3) global pose of the local frame (broadcast against poses' leading dims).
    Returns:
        (..., n, 3) local (x, y, heading), heading in [-pi, pi].
    """
    poses = np.asarray(poses, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    theta = -origin[..., 2]                                                   # (...)
    c, s = np.cos(theta), np.sin(theta)
    rot = np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)   # (..., 2, 2) C order
    rel = np.ascontiguousarray(poses - origin[..., None, :])                 # (..., n, 3), rows of 3 as upstream
    xy = rel[..., :2] @ np.swapaxes(rot, -1, -2)                              # (..., n, 2): (n, 2) @ R.T each
    heading = np.arctan2(np.sin(rel[..., 2]), np.cos(rel[..., 2]))           # (..., n)
    return np.concatenate([xy, heading[..., None]], axis=-1)


def local_to_global(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Map local poses in the frame of `origin` to the global frame (inverse of `global_to_local`).

    Args:
        poses: (..., n, 3) local (x, y, heading).
        origin: (..., 3) global pose of the local frame.
    Returns:
        (..., n, 3) global (x, y, heading), heading wrapped to (-pi, pi].
    """
    poses = np.asarray(poses, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)[..., None, :]
    c, s = np.cos(origin[..., 2]), np.sin(origin[..., 2])
    x = origin[..., 0] + c * poses[..., 0] - s * poses[..., 1]
    y = origin[..., 1] + s * poses[..., 0] + c * poses[..., 1]
    h = wrap_angle(poses[..., 2] + origin[..., 2])
    return np.stack([x, y, h], axis=-1)


#: pyquaternion's `is_unit` tolerance: a quaternion with |1 - |q|^2| below it is not normalised.
PYQUATERNION_UNIT_TOLERANCE = 1e-14


def yaw_from_quaternion(q_wxyz: np.ndarray) -> np.ndarray:
    """Yaw of (w, x, y, z) quaternions, bit for bit as pyquaternion's `Quaternion(*q).yaw_pitch_roll[0]`.

    That is NAVSIM's ego heading (`Scene._build_ego_status`). The steps, each the same float64 operation as
    pyquaternion 0.9.9's:
    1. s = |q|^2 as `np.dot(q, q)` (BLAS ddot; here through matmul's vector-vector case, the same call);
    2. only if not |1 - s| < 1e-14 (`is_unit`) and sqrt(s) > 0: q = q / sqrt(s) (`_normalise`); a zero or
       NaN quaternion is left as it is (a zero one has yaw 0);
    3. yaw = arctan2(2 (w z - x y), 1 - 2 (y^2 + z^2)), the squares as libm `pow(v, 2)` (what numpy's
       scalar `**` calls; it differs from v * v in the last bit for about 1 value in 1000).

    Note pyquaternion's `- x y` (the textbook z-y-x yaw has `+ x y`): with pitch and roll not zero the two
    differ by about 2 x y rad; NAVSIM's is this one.

    Args:
        q_wxyz: (..., 4) quaternions in w, x, y, z order (any float dtype; computed in float64).
    Returns:
        (...) yaw in radians, [-pi, pi].
    """
    q = np.array(q_wxyz, dtype=np.float64).reshape(-1, 4)                    # (N, 4), a C-contiguous copy
    lead = np.shape(q_wxyz)[:-1]
    sum_sq = (q[:, None, :] @ q[:, :, None])[:, 0, 0]                        # (N,) BLAS ddot of each row
    with np.errstate(invalid="ignore"):
        norm = np.sqrt(sum_sq)
        rescale = ~(np.abs(1.0 - sum_sq) < PYQUATERNION_UNIT_TOLERANCE) & (norm > 0)
    q = np.where(rescale[:, None], q / np.where(rescale, norm, 1.0)[:, None], q)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    num = 2.0 * (w * z - x * y)
    den = 1.0 - 2.0 * (np.float_power(y, 2.0) + np.float_power(z, 2.0))     # float_power: libm pow, no v*v path
    return np.arctan2(num, den).reshape(lead)


def quaternion_from_yaw(yaw: np.ndarray | float) -> np.ndarray:
    """(w, x, y, z) quaternion of a rotation about +z.

    Args:
        yaw: (...) radians.
    Returns:
        (..., 4) unit quaternions, w >= 0.
    """
    yaw = np.asarray(yaw, dtype=np.float64)
    half = 0.5 * yaw
    w, z = np.cos(half), np.sin(half)
    sign = np.where(w < 0, -1.0, 1.0)
    zeros = np.zeros_like(yaw)
    return np.stack([w * sign, zeros, zeros, z * sign], axis=-1)


#: Below this step length (m) an x, y-only trajectory keeps the previous pose's heading.
MIN_STEP_M = 1e-3


def heading_from_xy(xy: np.ndarray) -> np.ndarray:
    """Headings of x, y-only trajectories from the direction of travel.

    Pose j's heading is the direction from pose j-1 (the origin for j = 0) to pose j; where that step is
    shorter than 1 mm (standing still) the previous heading is kept (0 at the start).

    Args:
        xy: (..., n, 2) positions in the ego frame (the origin (0, 0) heading 0 precedes them).
    Returns:
        (..., n) headings in rad.
    """
    xy = np.asarray(xy, dtype=np.float64)
    prev = np.concatenate([np.zeros_like(xy[..., :1, :]), xy[..., :-1, :]], axis=-2)  # (..., n, 2)
    step = xy - prev
    moving = np.hypot(step[..., 0], step[..., 1]) >= MIN_STEP_M                      # (..., n)
    raw = np.arctan2(step[..., 1], step[..., 0])
    n = xy.shape[-2]
    idx = np.where(moving, np.arange(n), -1)
    last = np.maximum.accumulate(idx, axis=-1)                                         # last moving pose <= j
    filled = np.take_along_axis(raw, np.maximum(last, 0), axis=-1)
    return np.where(last >= 0, filled, 0.0)


def constant_velocity_poses(velocity: np.ndarray, num_poses: int = 8, interval_s: float = 0.5) -> np.ndarray:
    """NAVSIM's ConstantVelocityAgent: poses ((i + 1) dt |v|, 0, 0), i < n, straight ahead in the ego frame.

    Args:
        velocity: (B, 2) ego velocity (vx, vy) at t0, ego frame.
    Returns:
        (B, n, 3) poses.
    """
    velocity = np.asarray(velocity, dtype=np.float64)
    speed = np.hypot(velocity[:, 0], velocity[:, 1])                                              # (B,)
    poses = np.zeros((len(speed), num_poses, 3))
    poses[..., 0] = speed[:, None] * ((np.arange(num_poses) + 1) * interval_s)[None]
    return poses
