"""The per-scene scoring context: everything the scorer needs from a scene's metric cache, as arrays.

This is the contract between the metric-cache builder (`pipelines.pdm.cache`) and the simulator /
scorer (`pipelines.pdm.simulation`, `pipelines.pdm.scorer`). It mirrors the fields of NAVSIM's
`MetricCache` (navsim/planning/metric_caching/metric_cache.py; v1.1 tag and main @ 0a380a9) that
scoring reads, restated as plain arrays (see shared/spec/navsim-metrics.md section 6).

Frames and units: global (map UTM) frame, metres, radians, integer microseconds. Object boxes are
centred boxes (x, y, heading, length, width). State arrays use the 11-column StateIndex layout:
0 x, 1 y, 2 heading, 3 vx, 4 vy, 5 ax, 6 ay, 7 steering_angle, 8 steering_rate,
9 angular_velocity, 10 angular_acceleration (rear axle; velocities/accelerations in the body frame).
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

BENCHMARK_VERSIONS = ("v1", "v2")


class StateIndex(enum.IntEnum):
    X = 0
    Y = 1
    HEADING = 2
    VELOCITY_X = 3
    VELOCITY_Y = 4
    ACCELERATION_X = 5
    ACCELERATION_Y = 6
    STEERING_ANGLE = 7
    STEERING_RATE = 8
    ANGULAR_VELOCITY = 9
    ANGULAR_ACCELERATION = 10


STATE_SIZE = 11


class MapLayer(enum.IntEnum):
    """nuPlan `SemanticMapLayer` values of the layers the drivable-area map holds."""

    LANE = 0
    INTERSECTION = 1
    STOP_LINE = 2
    TURN_STOP = 3
    CROSSWALK = 4
    DRIVABLE_AREA = 5
    YIELD = 6
    TRAFFIC_LIGHT = 7
    STOP_SIGN = 8
    EXTENDED_PUDO = 9
    SPEED_BUMP = 10
    LANE_CONNECTOR = 11
    BASELINE_PATHS = 12
    BOUNDARIES = 13
    WALKWAYS = 14
    CARPARK_AREA = 15
    PUDO = 16
    ROADBLOCK = 17
    ROADBLOCK_CONNECTOR = 18


class SceneType(enum.IntEnum):
    ORIGINAL = 0
    SYNTHETIC = 1


@dataclass(frozen=True, eq=False)
class ScoringContext:
    """One scene's metric cache, as arrays.

    Attributes (shapes; D drivable polygons, M object instances over all steps, U tracks, R red-light
    instances over all steps, C centerline vertices):
        version: "v1" or "v2" (a cache is version-specific: PDM-Closed and the horizon differ).
        token, log_name, map_location: identifiers.
        scene_type: SceneType.
        t0_us: timestamp of the current frame.
        initial_state: (11,) initial ego state (steering, angular velocity/acceleration = 0).
        pdm_closed_poses: (P, 3) PDM-Closed trajectory, global poses at t0 + 0.1 s * i (P = 51).
        centerline: (C, 3) PDM centerline (x, y, heading), global.
        route_lane_ids: ids of the lanes and lane connectors of the corrected route.
        map_polygons: (D,) shapely Polygons of the drivable-area map (in NAVSIM's insertion order).
        map_types: (D,) int, MapLayer codes (ROADBLOCK, LANE, LANE_CONNECTOR, INTERSECTION, CARPARK_AREA).
        map_tokens: (D,) str map-object ids.
        num_obs_steps: number of 10 Hz observation steps (v2 41, v1 51).
        obj_step: (M,) int step index of each object instance.
        obj_track: (M,) int index into the track arrays.
        obj_box: (M, 5) float (x, y, heading, length, width), box centre.
        track_tokens: (U,) str.
        track_is_agent: (U,) bool, type at first appearance is an Agent (vehicle, pedestrian, bicycle, ego).
        track_velocity: (U, 2) global velocity at first appearance (0 for static objects).
        track_type: (U,) str nuPlan-style type name at first appearance ("vehicle", "traffic_cone", ...).
        red_step: (R,) int step index; red_lane_connector: (R,) str lane-connector id (token =
            "red_light_<id>"); red_polygons: (R,) shapely Polygons. Empty in v1.
        past_times_us: (4,) history knot times (frames -3..0); past_states: (4, 11) history knot states.
        human_future: (8, 3) logged future poses, local to t0, 0.5 s apart (None for synthetic scenes).
        pdm_closed_collided: the tokens PDM-Closed's observation held as collided after this scene (upstream
            `PDMObservation.collided_track_ids`: earlier scenes' under `pdm_closed_memory = "navsim"`, then this
            scene's t0 overlaps; track tokens and `red_light_<id>`), first-append order, no repeats.
        pdm_closed_unstable: PDM-Closed's choice among its proposals sits on a knife edge (a near tie, or a
            proposal metric within rounding of a threshold), so EP of every candidate may differ from NAVSIM's
            (see `pipelines.pdm.unstable`).
    """

    version: str
    token: str
    log_name: str
    map_location: str
    scene_type: SceneType
    t0_us: int
    initial_state: np.ndarray
    pdm_closed_poses: np.ndarray
    centerline: np.ndarray
    route_lane_ids: tuple[str, ...]
    map_polygons: np.ndarray
    map_types: np.ndarray
    map_tokens: np.ndarray
    num_obs_steps: int
    obj_step: np.ndarray
    obj_track: np.ndarray
    obj_box: np.ndarray
    track_tokens: np.ndarray
    track_is_agent: np.ndarray
    track_velocity: np.ndarray
    track_type: np.ndarray
    red_step: np.ndarray
    red_lane_connector: np.ndarray
    red_polygons: np.ndarray
    past_times_us: np.ndarray
    past_states: np.ndarray
    human_future: np.ndarray | None
    pdm_closed_collided: tuple[str, ...] = ()
    pdm_closed_unstable: bool = False
