"""The metric-cache builder: one scene (SceneWindow + map) -> its ScoringContext.

Reproduces what NAVSIM's `MetricCacheProcessor.compute_metric_cache` stores (shared/spec/navsim-metrics.md
1.2-1.3, 2.1-2.3, 6; upstream `navsim/planning/metric_caching/metric_cache_processor.py` at main @ 0a380a9
for v2 and tag v1.1 for v1), as arrays:

- initial state: the current frame's rear-axle pose (yaw from the quaternion, float64), velocity and
  acceleration from `ego_dynamic_state` rounded through float32 (NAVSIM's `EgoStatus` holds them as float32
  arrays and builds every `EgoState` of the metric cache from it: `common/dataclasses.py::_build_ego_status`,
  `navsim_scenario_utils.py::ego_status_to_ego_state`), steering / angular terms 0; the past states alike;
- route: the log's roadblock ids, corrected (route.py); route lanes = interior edges of the corrected blocks;
- drivable-area map: objects intersecting the 200 m x 200 m square around the ego *centre* (rear axle +
  1.461 m along the heading): roadblock polygons (ROADBLOCK), then the lanes of each roadblock (LANE) and
  the lane connectors of each roadblock connector (LANE_CONNECTOR), then intersections and carparks;
- centerline: Dijkstra over the corrected route lanes from the starting lane (route.py);
- PDM-Closed: 15 IDM proposals simulated and scored with the version's scorer, best one kept (pdm_closed.py);
- observation: 2 Hz boxes interpolated to 10 Hz (observation.py; v2 41 steps / 4 s, v1 51 steps / 5 s);
- red lights (v2 only): per step, red connectors of the *uncorrected* route (sample-and-hold);
- past trajectory knots (frames -3..0, v2 HC) and the human future (8 poses at 0.5 s, original scenes).

Units: metres, seconds (timestamps integer microseconds), radians; global (map UTM) frame.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Iterator, Sequence

import numpy as np
import shapely

from pipelines.core.errors import ConfigError, MissingDataError
from pipelines.scenes.model import SceneWindow

from .config import get_config
from .context import BENCHMARK_VERSIONS, STATE_SIZE, MapLayer, SceneType, ScoringContext
from .observation import frame_boxes, interpolate_observation, red_lights_per_step
from .metrics import box_corners, polygons_from_corners
from .pdm_closed import Forecast, PDMClosedConfig, T0Objects, ego_boxes, run_pdm_closed
from .route import PDMPath, RouteError, centerline_path, correct_route, load_route, starting_lane

#: horizon (s) of the 2 Hz annotations interpolated into the scoring observation, per version
OBSERVATION_HORIZON_S = {"v2": 4.0, "v1": 5.0}
PAST_KNOTS = 4
HUMAN_FUTURE_POSES = 8
SYNTHETIC_TOKEN_LENGTH = 17
DRIVABLE_QUERY_LAYERS = ("ROADBLOCK", "ROADBLOCK_CONNECTOR", "INTERSECTION", "CARPARK_AREA")


#: "navsim": PDM-Closed remembers, within a log, the tracks and red lights it collided with in the earlier
#: scenes of the split (NAVSIM's caching reuses one planner per worker); "per-scene": every scene starts fresh.
PDM_CLOSED_MEMORY = ("navsim", "per-scene")


def check_pdm_closed_memory(value: str) -> str:
    if value not in PDM_CLOSED_MEMORY:
        raise ConfigError(f"pdm_closed_memory = {value!r}", expected="one of " + ", ".join(PDM_CLOSED_MEMORY),
                          fix='set pdm_closed_memory = "navsim" (NAVSIM\'s metric caching, the default) or '
                              '"per-scene" (every scene\'s PDM-Closed built fresh)')
    return value


@dataclass(frozen=True)
class MetricCacheConfig:
    """How a scene's metric cache is built.

    version: "v1" or "v2"; map_radius_m: half-size of the drivable-map query square; closed: PDM-Closed;
    pdm_closed_memory: "navsim" (the collided set is carried from scene to scene of a log, `build_log_contexts`)
    or "per-scene".
    """

    version: str = "v2"
    map_radius_m: float = 100.0
    closed: PDMClosedConfig = dataclasses.field(default_factory=PDMClosedConfig)
    pdm_closed_memory: str = "navsim"

    def __post_init__(self) -> None:
        if self.version not in BENCHMARK_VERSIONS:
            raise ConfigError(f"unknown benchmark version {self.version!r}", expected="one of v1, v2",
                              fix="pass --benchmark v1 or --benchmark v2")
        check_pdm_closed_memory(self.pdm_closed_memory)


def navsim_dynamics(ego_dynamic_state: np.ndarray) -> np.ndarray:
    """(4,) vx, vy, ax, ay as NAVSIM's metric cache sees them: the log's values rounded to float32 (its
    `EgoStatus.ego_velocity` / `ego_acceleration` arrays), returned as float64. Only the metric cache rounds:
    the extract table keeps the log's float64 values."""
    return np.asarray(ego_dynamic_state, dtype=np.float64)[:4].astype(np.float32).astype(np.float64)


def ego_state(frame: Any) -> np.ndarray:
    """(11,) NAVSIM's EgoState of a frame as a state row: rear-axle pose (float64), float32-rounded
    velocity and acceleration, steering and angular terms 0."""
    s = np.zeros(STATE_SIZE)
    s[:3] = frame.ego_pose
    s[3:7] = navsim_dynamics(frame.ego_dynamic_state)
    return s


def initial_state(window: SceneWindow) -> np.ndarray:
    """(11,) initial ego state of a scene (`ego_state` of its current frame)."""
    return ego_state(window.current_frame)


@dataclass(frozen=True, eq=False)
class DrivableMap:
    """polygons (D,), types (D,) MapLayer codes, tokens (D,) str, tree: STRtree (node capacity 10)."""

    polygons: np.ndarray
    types: np.ndarray
    tokens: np.ndarray
    tree: shapely.STRtree


def drivable_map(nmap: Any, center_xy: np.ndarray, radius_m: float) -> DrivableMap:
    """NAVSIM's `PDMDrivableMap.from_simulation` at the ego centre."""
    found = nmap.proximal(DRIVABLE_QUERY_LAYERS, float(center_xy[0]), float(center_xy[1]), radius_m)
    polys, types, toks = [], [], []
    for fid in found["ROADBLOCK"]:
        polys.append(nmap.roadblock(fid).polygon)
        types.append(MapLayer.ROADBLOCK)
        toks.append(str(fid))
    for fid in found["ROADBLOCK"]:
        for lid in nmap.roadblock(fid).interior_ids:
            polys.append(nmap.lane(lid).polygon)
            types.append(MapLayer.LANE)
            toks.append(str(lid))
    for fid in found["ROADBLOCK_CONNECTOR"]:
        for cid in nmap.roadblock_connector(fid).interior_ids:
            polys.append(nmap.lane_connector(cid).polygon)
            types.append(MapLayer.LANE_CONNECTOR)
            toks.append(str(cid))
    for layer, code in (("INTERSECTION", MapLayer.INTERSECTION), ("CARPARK_AREA", MapLayer.CARPARK_AREA)):
        for fid in found[layer]:
            polys.append(nmap.polygon(layer, fid))
            types.append(code)
            toks.append(str(fid))
    polygons = np.array(polys, dtype=object) if polys else np.zeros(0, dtype=object)
    return DrivableMap(polygons, np.array(types, dtype=np.int64), np.array(toks, dtype=object),
                       shapely.STRtree(polygons, node_capacity=10))


def _frames_from_t0(window: SceneWindow, n: int, token: str, version: str) -> tuple:
    c = window.current_index
    frames = window.log.frames[c:c + n]
    if len(frames) < n:
        raise MissingDataError(
            f"scene {token} has {len(frames) - 1} future frames in its log",
            expected=f"at least {n - 1} (the {version} observation covers {(n - 1) * 0.5:.1f} s)",
            fix="use scenes with enough future frames (num_future_frames >= 8 for v2, 10 for v1)")
    return frames


def build_context(window: SceneWindow, nmap: Any, config: MetricCacheConfig = MetricCacheConfig(), *,
                  remembered: Sequence[str] = ()) -> ScoringContext:
    """Build one scene's ScoringContext (its metric cache).

    Args:
        window: the scene (current frame = window.current_frame).
        nmap: the scene's map (`pipelines.scenes.maps.load_map(root, log.map_location)`).
        config: version and PDM-Closed settings.
        remembered: tokens PDM-Closed collided with in earlier scenes (the previous scene's
            `pdm_closed_collided`; `build_log_contexts` threads them); () for a fresh planner.
    Returns:
        The ScoringContext (pdm_closed_poses (51, 3), centerline (C, 3), pdm_closed_collided, ...).
    Raises:
        RouteError: route missing or not on the map; MissingDataError: too few future frames.
    """
    version = config.version
    pdm_config = get_config(version)
    frame = window.current_frame
    token = window.token
    horizon = OBSERVATION_HORIZON_S[version]
    n_src = int(horizon / 0.5) + 1
    frames = _frames_from_t0(window, n_src, token, version)

    state0 = initial_state(window)
    pose = state0[:3]
    ego_box = ego_boxes(pose, config.closed)
    footprint = polygons_from_corners(box_corners(ego_box))

    route = load_route(nmap, frame.roadblock_ids, token=token)
    corrected = load_route(nmap, correct_route(nmap, pose, route), token=token)
    dmap = drivable_map(nmap, ego_box[:2], config.map_radius_m)

    start = starting_lane(corrected, pose, ego_box[:2], footprint, dmap.tokens, dmap.tree)
    if start is None:
        raise RouteError(f"scene {token}: no starting lane on the corrected route {list(corrected.blocks)}",
                         fix="check the scene's roadblock_ids against its map")
    raw_centerline, _plan = centerline_path(nmap, corrected, start)
    centerline = PDMPath(raw_centerline)

    # observation (10 Hz) and red lights (v2)
    obs = interpolate_observation(frames, horizon)
    if pdm_config.has_traffic_lights:
        red_step, red_ids, red_polys = red_lights_per_step(frames, route.lanes, obs.num_steps)
    else:
        red_step, red_ids, red_polys = np.zeros(0, np.int64), np.zeros(0, object), np.zeros(0, object)

    # past knots (frames -3..0) and the human future
    c = window.current_index
    lo = max(0, c - (PAST_KNOTS - 1))
    past_frames = window.log.frames[lo:c + 1]
    past_times = np.array([f.timestamp_us for f in past_frames], dtype=np.int64)
    past_states = np.stack([ego_state(f) for f in past_frames])
    synthetic = len(token) == SYNTHETIC_TOKEN_LENGTH
    human = None
    if not synthetic and window.num_future_frames >= HUMAN_FUTURE_POSES:
        human = window.future_trajectory(HUMAN_FUTURE_POSES)

    base = ScoringContext(
        version=version, token=token, log_name=frame.log_name, map_location=frame.map_location,
        scene_type=SceneType.SYNTHETIC if synthetic else SceneType.ORIGINAL, t0_us=int(frame.timestamp_us),
        initial_state=state0, pdm_closed_poses=np.zeros((config.closed.trajectory_steps + 1, 3)),
        centerline=centerline.states.copy(), route_lane_ids=corrected.lane_ids,
        map_polygons=dmap.polygons, map_types=dmap.types, map_tokens=dmap.tokens,
        num_obs_steps=obs.num_steps, obj_step=obs.obj_step, obj_track=obs.obj_track, obj_box=obs.obj_box,
        track_tokens=obs.track_tokens, track_is_agent=obs.track_is_agent, track_velocity=obs.track_velocity,
        track_type=obs.track_type, red_step=red_step, red_lane_connector=red_ids, red_polygons=red_polys,
        past_times_us=past_times, past_states=past_states, human_future=human)

    # PDM-Closed (t0 objects, red lights of the t0 status on the corrected route)
    gb = frame_boxes(frame)
    t0_red = [(str(i), corrected.lanes[str(i)].polygon) for i, red in frame.traffic_lights
              if bool(red) and str(i) in corrected.lanes]
    forecast = Forecast(pose, T0Objects(gb.boxes, gb.velocity, gb.names, gb.tokens),
                        [r[0] for r in t0_red], [r[1] for r in t0_red], config.closed, remembered=remembered)
    closed = run_pdm_closed(state0, centerline, start.speed_limit_mps, forecast, base, pdm_config, config.closed)
    return dataclasses.replace(base, pdm_closed_poses=closed.poses, pdm_closed_collided=forecast.collided_order,
                               pdm_closed_unstable=closed.unstable)


def build_log_contexts(windows: Sequence[SceneWindow], nmap: Any, config: MetricCacheConfig = MetricCacheConfig()
                       ) -> Iterator[tuple[SceneWindow, ScoringContext | Exception]]:
    """The metric caches of one log's scenes, in the order given (NAVSIM's caching visits a log's scenes of the
    split in window order), with PDM-Closed's memory as `config.pdm_closed_memory` says.

    "navsim": each scene's PDM-Closed starts from the previous successful scene's `pdm_closed_collided` (upstream
    reuses one planner, whose observation never forgets, for every scene a worker caches); a failed scene
    changes nothing. "per-scene": every scene starts with nothing remembered.

    Yields:
        (window, context) or (window, the exception that scene raised), one per window.
    """
    remembered: tuple[str, ...] = ()
    for w in windows:
        try:
            ctx = build_context(w, nmap, config, remembered=remembered)
        except Exception as exc:  # the caller records it; the memory stays as it was
            yield w, exc
            continue
        if config.pdm_closed_memory == "navsim":
            remembered = ctx.pdm_closed_collided
        yield w, ctx


def load_scene_map(maps_root: Any, location: str) -> Any:
    """The scene's map through the maps API (cached per process)."""
    from pipelines.scenes.maps import load_map
    return load_map(maps_root, location)
