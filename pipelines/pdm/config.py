"""Every constant of NAVSIM's PDM simulation and scoring, one frozen config per benchmark version.

Reproduces the defaults of NAVSIM v1 (tag v1.1) and v2 (main @ 0a380a9, v2.2 + human-filter fix):
`PDMScorerConfig` (pdm_scorer.py), the comfort constants (pdm_comfort_metrics.py), `BatchLQRTracker`
(batch_lqr.py), `BatchKinematicBicycleModel` (batch_kinematic_bicycle.py), the Pacifica vehicle
(nuplan vehicle_parameters.py). Source of every number: shared/spec/navsim-metrics.md sections 1-4, 8.
Units are in the field names (m, s, rad, m/s, us ...).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from ..core.errors import ConfigError


@dataclass(frozen=True)
class VehicleConfig:
    """Chrysler Pacifica (nuPlan `get_pacifica_parameters`), spec 1.4."""

    width_m: float = 1.1485 * 2.0
    front_length_m: float = 4.049  # rear axle -> front bumper
    rear_length_m: float = 1.127  # rear axle -> rear bumper
    wheel_base_m: float = 3.089
    cog_position_from_rear_axle_m: float = 1.67  # unused by the metrics
    height_m: float = 1.777

    @property
    def length_m(self) -> float:
        return self.front_length_m + self.rear_length_m

    @property
    def half_length_m(self) -> float:
        return self.length_m / 2.0

    @property
    def half_width_m(self) -> float:
        return self.width_m / 2.0

    @property
    def rear_axle_to_center_m(self) -> float:
        return self.half_length_m - self.rear_length_m


@dataclass(frozen=True)
class LQRConfig:
    """Batch LQR tracker defaults (spec 1.7)."""

    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)  # lateral error, heading error, steering angle
    r_lateral: float = 1.0
    discretization_time_s: float = 0.1
    tracking_horizon_steps: int = 10
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    initial_curvature_penalty: float = 1e-10
    stopping_proportional_gain: float = 0.5
    stopping_velocity_mps: float = 0.2


@dataclass(frozen=True)
class BicycleConfig:
    """Batch kinematic bicycle model defaults (spec 1.8)."""

    max_steering_angle_rad: float = 1.0471975511965976  # pi / 3
    accel_time_constant_s: float = 0.2
    steering_angle_time_constant_s: float = 0.05


@dataclass(frozen=True)
class ComfortConfig:
    """Comfort bounds (strict, spec 3.8) and Savitzky-Golay windows per version.

    A window of 0 means "the whole sequence" (v1 uses n = 41 for accelerations and jerk derivatives).
    """

    max_abs_mag_jerk_mps3: float = 8.37
    max_abs_lat_accel_mps2: float = 4.89
    max_lon_accel_mps2: float = 2.40
    min_lon_accel_mps2: float = -4.05
    max_abs_yaw_accel_radps2: float = 1.93
    max_abs_lon_jerk_mps3: float = 4.13
    max_abs_yaw_rate_radps: float = 0.95
    # windows (samples); 0 = full sequence length
    accel_window: int = 8  # lon/lat acceleration smoothing
    accel_poly_order: int = 2
    jerk_accel_window: int = 8  # acceleration smoothing before the jerk derivative
    jerk_window: int = 15  # derivative window of jerk
    jerk_poly_order: int = 2
    yaw_window: int = 5  # both versions ignore their window argument: always 5
    yaw_rate_poly_order: int = 2
    yaw_accel_poly_order: int = 3
    round_decimals: int = 8
    # "center" longitudinal acceleration a_cx = ax + d (w^2 + alpha) (v2), rear-axle ax (v1)
    center_acceleration: bool = True


@dataclass(frozen=True)
class ExtendedComfortConfig:
    """Two-frame extended comfort (v2, spec 3.11). Bounds are non-strict (<=)."""

    max_rms_accel_mps2: float = 0.7
    max_rms_jerk_mps3: float = 0.5
    max_rms_yaw_rate_radps: float = 0.1
    max_rms_yaw_accel_radps2: float = 0.1
    accel_window: int = 8
    jerk_window: int = 15
    yaw_window: int = 5
    poly_order: int = 2  # for every feature, yaw acceleration included (comfort uses 3)
    default_shift_steps: int = 5  # 0.5 s between consecutive frames
    max_frame_gap_s: float = 0.55


@dataclass(frozen=True)
class KnifeEdgeConfig:
    """How close to a threshold a metric's deciding quantity must be to flag the outcome `unstable`.

    Not NAVSIM constants: margins far above the rounding differences between two correct implementations (ours
    and NAVSIM's simulated states agree to ~1e-12; NAVSIM's own builds differ in the last bit of a dot product),
    and far below anything a real or synthetic scene produces by chance. See `pipelines.pdm.unstable`.
    """

    unit_dot_tol: float = 1e-12  # |1 - |dot|| of the unit vectors in nuPlan's relative-angle test
    angle_tol_rad: float = 1e-9  # relative angle vs the 30 / 150 degree ahead / behind thresholds
    speed_tol_mps: float = 1e-9  # ego / track speed vs the stopped-speed thresholds
    distance_tol_m: float = 1e-9  # box contacts, bumper contact, centerline distance, DDC and EP thresholds
    comfort_tol: float = 1e-6  # comfort and extended-comfort values vs their bounds (units of each bound)
    # PDM-Closed: best proposal score vs a different proposal's; two implementations' proposal scores differ by
    # ~1e-14 (states within 1e-12 m), so a gap above 1e-11 is decided the same way by both
    score_tie_tol: float = 1e-11
    # PDM-Closed: proposals whose poses agree to this are the same trajectory (a flip between them moves EP ~1e-10)
    same_trajectory_tol_m: float = 1e-9


@dataclass(frozen=True)
class PDMConfig:
    """All constants of one NAVSIM benchmark version (see module docstring)."""

    version: str
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    lqr: LQRConfig = field(default_factory=LQRConfig)
    bicycle: BicycleConfig = field(default_factory=BicycleConfig)
    comfort: ComfortConfig = field(default_factory=ComfortConfig)
    extended_comfort: ExtendedComfortConfig = field(default_factory=ExtendedComfortConfig)
    knife_edge: KnifeEdgeConfig = field(default_factory=KnifeEdgeConfig)

    # simulation / proposal sampling
    dt_s: float = 0.1
    horizon_steps: int = 40  # 41 states, 0..4 s
    step_us: int = 100_000
    # nuPlan's motion model integrates with TimePoint(100000).time_s = 100000 * 1e-6
    motion_dt_s: float = 100_000 * 1e-6

    # collisions
    collision_stopped_speed_mps: float = 5e-2  # get_collision_type / is_track_stopped
    ttc_stopped_speed_mps: float = 5e-3
    ttc_offsets_steps: tuple[int, ...] = (0, 3, 6, 9)  # arange(0, int(1.0 * 10), 3)
    ttc_last_step: int = 31  # v2: 40 - 9; v1: 40
    agent_ahead_angle_deg: float = 30.0
    agent_behind_angle_deg: float = 150.0
    red_light_token: str = "red_light"

    # driving direction
    driving_direction_horizon_s: float = 1.0
    driving_direction_compliance_threshold_m: float = 2.0
    driving_direction_violation_threshold_m: float = 6.0
    ddc_intersection_exemption: bool = True  # v2 only

    # lane keeping (v2)
    lane_keeping_deviation_limit_m: float = 0.5
    lane_keeping_horizon_window_s: float = 2.0

    # progress
    progress_distance_threshold_m: float = 5.0

    # weights and multipliers
    progress_weight: float = 5.0
    ttc_weight: float = 5.0
    comfort_weight: float = 0.0  # v1 C
    driving_direction_weight: float = 0.0  # v1 DDC (weight 0)
    lane_keeping_weight: float = 0.0  # v2
    history_comfort_weight: float = 0.0  # v2
    two_frame_extended_comfort_weight: float = 0.0  # v2
    multipliers: tuple[str, ...] = ()

    # evaluation semantics
    human_penalty_filter: bool = False  # v2 True (original scenes only)
    remove_initial_overlaps: bool = False  # v2 log replay removes tracks overlapping the t0 ego box
    has_traffic_lights: bool = False
    num_obs_steps: int = 41

    @property
    def num_states(self) -> int:
        return self.horizon_steps + 1


V1_CONFIG = PDMConfig(
    version="v1",
    comfort=ComfortConfig(accel_window=0, jerk_window=0, center_acceleration=False),
    ttc_last_step=40,
    ddc_intersection_exemption=False,
    comfort_weight=2.0,
    driving_direction_weight=0.0,
    multipliers=("no_at_fault_collisions", "drivable_area_compliance"),
    human_penalty_filter=False,
    remove_initial_overlaps=False,
    has_traffic_lights=False,
    num_obs_steps=51,
)

V2_CONFIG = PDMConfig(
    version="v2",
    ttc_last_step=31,
    ddc_intersection_exemption=True,
    lane_keeping_weight=2.0,
    history_comfort_weight=2.0,
    two_frame_extended_comfort_weight=2.0,
    multipliers=(
        "no_at_fault_collisions",
        "drivable_area_compliance",
        "traffic_light_compliance",
        "driving_direction_compliance",
    ),
    human_penalty_filter=True,
    remove_initial_overlaps=True,
    has_traffic_lights=True,
    num_obs_steps=41,
)

_CONFIGS = {"v1": V1_CONFIG, "v2": V2_CONFIG}

#: The per-entry PDM sub-scores of `cddrive cache-metrics` targets (what the planner's sim heads learn), by
#: NAVSIM's result field names in the order of NAVSIM's CSV. Not among them: v2's two-frame extended comfort
#: (it compares a scene's trajectory with the previous scene's, not a property of one entry), and the other
#: target columns (progress_m, multiplicative_metrics_prod, score, score_unfiltered, the `unstable` bitmask).
TARGET_SUBSCORES = {
    "v1": ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress", "time_to_collision_within_bound",
           "comfort", "driving_direction_compliance"),
    "v2": ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
           "traffic_light_compliance", "ego_progress", "time_to_collision_within_bound", "lane_keeping",
           "history_comfort"),
}


def get_config(version: str) -> PDMConfig:
    """The frozen config of a benchmark version.

    Args:
        version: "v1" (NAVSIM tag v1.1, PDMS) or "v2" (NAVSIM main @ 0a380a9, EPDMS).
    Returns:
        The PDMConfig of that version.
    Raises:
        ConfigError: unknown version.
    """
    try:
        return _CONFIGS[version]
    except (KeyError, TypeError):
        raise ConfigError(
            f"unknown benchmark version {version!r}",
            expected="one of v1, v2",
            fix="pass --benchmark v1 or --benchmark v2",
        ) from None
