"""Pure builders of the planner's per-scene inputs and targets, as NAVSIM's TransFuser and WoTE build them.

Reproduces (restated, not copied) `TransfuserFeatureBuilder` / `TransfuserTargetBuilder`
(navsim/agents/transfuser/transfuser_features.py, main @ 0a380a9) and WoTE's additions
(navsim/agents/WoTE/WoTE_targets.py: class 7 = ego box, the future BEV map of one sampled vocabulary entry):

- `lidar_histogram`: np.histogramdd over x, y with edges linspace(-32, 32, 257) (half-open bins, the last
  closed), of the points with 0.2 < z < 100 (float32 comparisons, as NumPy makes them), counts clipped at 5.
  Returned as uint8 counts; the tensor NAVSIM feeds is counts / 5 (float32), dim 0 = x bins, dim 1 = y bins.
- `stitch_cameras`: rows 28:-28 of CAM_L0 | CAM_F0 | CAM_R0, columns 416:-416 of the side cameras, stitched to
  1024 x 4096 and resized to 256 x 1024 with cv2.resize's INTER_LINEAR rule, which at this exact 4x scale is
  the rounded mean (sum + 2) >> 2 of the 2 x 2 pixels at rows/columns 4i+1, 4i+2 (uint8 fixed point).
- `status_vector`: driving command (4), velocity (2), acceleration (2) of the current frame, float32.
- `agent_targets`: "vehicle" boxes with |x|, |y| <= 32 m (inclusive), (x, y, heading, length, width) float32,
  the 30 nearest by float32 distance (stable order on ties), zero-padded, with a valid mask.
- BEV semantic maps (`BevPainter`): classes painted in order 1 road (LANE + INTERSECTION polygons), 2 walkways,
  3 centerlines (LANE + LANE_CONNECTOR baselines, thickness 2), 4 static objects, 5 vehicles, 6 pedestrians,
  7 ego box; map objects from get_proximal_map_objects(ego, 32 m); geometry to the ego frame (translate,
  then rotate), metres -> pixel (x / 0.25, y / 0.25 + 128) truncated to int32, drawn with OpenCV's rules
  (`raster`) in a 256 x 128 image (rows = y, columns = x) and transposed to (128 x-rows, 256 y-columns).
  Boxes are nuPlan OrientedBox polygons (FL, RL, RR, FR corners), centred on their (x, y); the ego box is
  4 m x 2 m centred on the rear axle (WoTE's [0, 0, 0, 4.0, 2.0, 1.8, 0]).
- Future BEV: annotations of the frame 4 s ahead moved into the current frame with the logged 4 s pose
  (rotate then translate, heading + dtheta), map layers at the current pose, ego box at the 4 s pose of the
  sampled vocabulary entry.

Shapes: points (3, N) or (6, N) float32; images (H, W, 3) uint8; BEV (128, 256) uint8 class ids.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import shapely

from pipelines.core.errors import DataFormatError
from pipelines.pdm.metrics import box_corners
from pipelines.scenes.maps import NuPlanMap
from pipelines.scenes.model import Annotations, Frame

from .config import FeatureConfig
from .raster import paint_polygons, thick_polylines

CAMERA_ORDER = ("CAM_L0", "CAM_F0", "CAM_R0")
RAW_CAMERA_SHAPE = (1080, 1920, 3)
STATIC_BOX_NAMES = ("czone_sign", "barrier", "traffic_cone", "generic_object")
#: BEV label -> (kind, layers or box names), NAVSIM's bev_semantic_classes (+ WoTE's 7 = ego box).
BEV_LAYERS = {
    1: ("polygon", ("LANE", "INTERSECTION")),
    2: ("polygon", ("WALKWAYS",)),
    3: ("linestring", ("LANE", "LANE_CONNECTOR")),
    4: ("box", STATIC_BOX_NAMES),
    5: ("box", ("vehicle",)),
    6: ("box", ("pedestrian",)),
}
EGO_LABEL = 7


# --------------------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------------------

def lidar_histogram(points: np.ndarray, config: FeatureConfig = FeatureConfig()) -> np.ndarray:
    """TransFuser's LiDAR BEV histogram as uint8 counts (clipped at hist_max_per_pixel).

    Args:
        points: (3 or more, N) point rows x, y, z (ego frame, metres), float32 as read from the PCD.
    Returns:
        (B, B) uint8 counts, B = 256: [i, j] = points with x in bin i, y in bin j.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[0] < 3:
        raise DataFormatError(f"point cloud has shape {pts.shape}", expected="(>= 3, N) rows x, y, z")
    x, y, z = pts[0], pts[1], pts[2]
    dt = z.dtype if np.issubdtype(z.dtype, np.floating) else np.float64
    keep = (z < dt.type(config.lidar_max_height_m)) & (z > dt.type(config.lidar_split_height_m))
    x, y = x[keep].astype(np.float64), y[keep].astype(np.float64)
    nb = config.lidar_bins
    lo, hi, ppm = config.lidar_min_m, config.lidar_max_m, int(config.lidar_pixels_per_m)
    inside = (x >= lo) & (x <= hi) & (y >= lo) & (y <= hi)
    x, y = x[inside], y[inside]
    # edges are exact multiples of 1/ppm, so the bin is floor((v - lo) * ppm); the top edge is closed
    ix = np.minimum(np.floor((x - lo) * ppm).astype(np.int64), nb - 1)
    iy = np.minimum(np.floor((y - lo) * ppm).astype(np.int64), nb - 1)
    counts = np.bincount(ix * nb + iy, minlength=nb * nb).reshape(nb, nb)
    return np.minimum(counts, config.hist_max_per_pixel).astype(np.uint8)


def lidar_tensor_values(config: FeatureConfig = FeatureConfig()) -> np.ndarray:
    """float32 value of each stored count, exactly NAVSIM's float32(count / hist_max) (float64 division)."""
    return (np.arange(config.hist_max_per_pixel + 1) / config.hist_max_per_pixel).astype(np.float32)


def stitch_cameras(l0: np.ndarray, f0: np.ndarray, r0: np.ndarray) -> np.ndarray:
    """TransFuser's camera input as uint8: crop, stitch L0 | F0 | R0, resize to 256 x 1024 (cv2 INTER_LINEAR).

    Args:
        l0, f0, r0: (1080, 1920, 3) uint8 RGB images.
    Returns:
        (256, 1024, 3) uint8; the planner's tensor is this / 255, channels first.
    """
    for name, img in zip(CAMERA_ORDER, (l0, f0, r0)):
        if img.shape != RAW_CAMERA_SHAPE or img.dtype != np.uint8:
            raise DataFormatError(f"{name} image has shape {img.shape} and dtype {img.dtype}",
                                  expected=f"{RAW_CAMERA_SHAPE} uint8 RGB (nuPlan's 1920 x 1080 cameras)")
    stitched = np.concatenate([l0[28:-28, 416:-416], f0[28:-28], r0[28:-28, 416:-416]], axis=1)  # (1024, 4096, 3)
    # INTER_LINEAR at scale 4: source position 4 i + 1.5, weights 1/2, 1/2 in both directions
    block = stitched.reshape(256, 4, 1024, 4, 3)[:, 1:3, :, 1:3].astype(np.uint16)
    return ((block.sum(axis=(1, 3)) + 2) >> 2).astype(np.uint8)


def status_vector(frame: Frame) -> np.ndarray:
    """(8,) float32: driving command one-hot (4), velocity (2), acceleration (2) in the ego frame."""
    return np.concatenate([np.asarray(frame.driving_command, dtype=np.float32).reshape(4),
                           np.asarray(frame.ego_dynamic_state[:2], dtype=np.float32),
                           np.asarray(frame.ego_dynamic_state[2:4], dtype=np.float32)])


# --------------------------------------------------------------------------------------------------
# agent targets
# --------------------------------------------------------------------------------------------------

def agent_targets(annotations: Annotations | None, config: FeatureConfig = FeatureConfig()
                  ) -> tuple[np.ndarray, np.ndarray]:
    """TransFuser's agent targets: nearest vehicles, (x, y, heading, length, width).

    Returns:
        states (A, 5) float32 zero-padded, valid (A,) bool; A = num_agents.
    """
    a = config.num_agents
    states = np.zeros((a, 5), dtype=np.float32)
    valid = np.zeros(a, dtype=bool)
    if annotations is None or len(annotations) == 0:
        return states, valid
    b = np.asarray(annotations.boxes, dtype=np.float64)
    r = config.agent_range_m
    keep = (np.asarray(annotations.names) == "vehicle") & (b[:, 0] >= -r) & (b[:, 0] <= r) & \
        (b[:, 1] >= -r) & (b[:, 1] <= r)
    sel = b[keep][:, [0, 1, 6, 3, 4]].astype(np.float32)
    if len(sel) == 0:
        return states, valid
    dist = np.sqrt(np.sum(sel[:, :2] * sel[:, :2], axis=-1))  # float32, as np.linalg.norm on float32
    order = np.argsort(dist, kind="stable")[:a]
    states[:len(order)] = sel[order]
    valid[:len(order)] = True
    return states, valid


# --------------------------------------------------------------------------------------------------
# BEV semantic maps
# --------------------------------------------------------------------------------------------------

def _to_pixels(xy_local: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """Local metres (..., 2) -> OpenCV points (col = x / s, row = y / s + W/2), truncated as astype(int32)."""
    centre = np.array([0.0, config.bev_shape[1] / 2.0])
    return (xy_local / config.bev_pixel_m + centre).astype(np.int32).astype(np.int64)


def _global_to_local_xy(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """shapely affinity translate(-x, -y) then rotate [cos, sin, -sin, cos]: (N, 2) -> (N, 2)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    dx, dy = xy[:, 0] - pose[0], xy[:, 1] - pose[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)


def box_pixels(boxes: np.ndarray, config: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    """OrientedBox polygons of (N, 5) (x, y, heading, length, width) local boxes -> (vertices, starts)."""
    if len(boxes) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(1, np.int64)
    corners = box_corners(np.asarray(boxes, dtype=np.float64))  # (N, 4, 2)
    return _to_pixels(corners, config).reshape(-1, 2), np.arange(0, 4 * len(boxes) + 1, 4)


@dataclass(frozen=True)
class MapGeometry:
    """The map layers of one scene in OpenCV pixel coordinates (vertices (V, 2) + offsets (P + 1,))."""

    road: tuple[np.ndarray, np.ndarray]
    walkways: tuple[np.ndarray, np.ndarray]
    centerlines: tuple[np.ndarray, np.ndarray]


def _rings_to_pixels(geoms: list, pose: np.ndarray, config: FeatureConfig, exterior: bool):
    if not geoms:
        return np.zeros((0, 2), np.int64), np.zeros(1, np.int64)
    arr = np.asarray(geoms, dtype=object)
    if exterior:
        parts = shapely.get_parts(arr)  # a MultiPolygon contributes each part's exterior
        arr = shapely.get_exterior_ring(parts)
    xy, which = shapely.get_coordinates(arr, return_index=True)
    counts = np.bincount(which, minlength=len(arr))
    px = _to_pixels(_global_to_local_xy(xy, pose), config)
    return px, np.concatenate([[0], np.cumsum(counts)])


def map_geometry(nmap: NuPlanMap, pose: np.ndarray, config: FeatureConfig = FeatureConfig()) -> MapGeometry:
    """Query and transform the BEV map layers around the global rear-axle `pose` (3,) (x, y, yaw)."""
    x, y = float(pose[0]), float(pose[1])
    near = nmap.proximal(["LANE", "INTERSECTION", "WALKWAYS", "LANE_CONNECTOR"], x, y, config.bev_radius_m)
    lanes = nmap.layer("LANE")
    road = [lanes.geometries[lanes.index[f]] for f in near["LANE"]]
    inter = nmap.layer("INTERSECTION")
    road += [inter.geometries[inter.index[f]] for f in near["INTERSECTION"]]
    walk = nmap.layer("WALKWAYS")
    walks = [walk.geometries[walk.index[f]] for f in near["WALKWAYS"]]
    lines = [nmap.lane(f).baseline for f in near["LANE"]]
    lines += [nmap.lane_connector(f).baseline for f in near["LANE_CONNECTOR"]]
    return MapGeometry(road=_rings_to_pixels(road, pose, config, True),
                       walkways=_rings_to_pixels(walks, pose, config, True),
                       centerlines=_rings_to_pixels(lines, pose, config, False))


def annotation_boxes(annotations: Annotations | None, names: tuple[str, ...]) -> np.ndarray:
    """(N, 5) (x, y, heading, length, width) of the boxes whose name is in `names`."""
    if annotations is None or len(annotations) == 0:
        return np.zeros((0, 5))
    b = np.asarray(annotations.boxes, dtype=np.float64)
    keep = np.isin(np.asarray(annotations.names), names)
    return b[keep][:, [0, 1, 6, 3, 4]]


def _concat(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate (vertices, starts) groups into one."""
    verts = np.concatenate([v for v, _ in parts])
    starts = np.concatenate([[0]] + [st[1:] + off for (_, st), off in
                                     zip(parts, np.cumsum([0] + [len(v) for v, _ in parts[:-1]]))])
    return verts, starts


def map_classes(geometry: MapGeometry, config: FeatureConfig = FeatureConfig()) -> np.ndarray:
    """The map classes 1 road, 2 walkways, 3 centerlines painted in order, in OpenCV layout (256 y-rows, 128 x-cols)."""
    h, w = config.bev_shape
    cv_shape = (w, h)  # OpenCV image: rows = y pixels, columns = x pixels
    verts, starts = _concat([geometry.road, geometry.walkways])
    labels = np.concatenate([np.full(len(geometry.road[1]) - 1, 1), np.full(len(geometry.walkways[1]) - 1, 2)])
    out = paint_polygons(verts, starts, labels, cv_shape)
    out[thick_polylines(*geometry.centerlines, cv_shape)] = 3
    return out


def bev_semantic_map(map_image: np.ndarray, boxes_by_label: dict[int, np.ndarray], ego_pose: np.ndarray,
                     config: FeatureConfig = FeatureConfig()) -> np.ndarray:
    """Paint one BEV semantic map: box classes 4-6 over the map classes, then the ego box (7).

    Args:
        map_image: (256, 128) uint8 map classes in OpenCV layout (`map_classes`); not modified.
        boxes_by_label: label (4, 5, 6) -> (N, 5) local boxes (x, y, heading, length, width).
        ego_pose: (3,) local pose of the ego box (its rear axle) (x, y, heading).
    Returns:
        (128, 256) uint8 class ids, [i, j] = x bin i (from 0 m), y bin j (from -32 m).
    """
    ego = np.array([[ego_pose[0], ego_pose[1], ego_pose[2], config.ego_length_m, config.ego_width_m]])
    groups = [(label, np.asarray(boxes_by_label.get(label, np.zeros((0, 5)))).reshape(-1, 5)) for label in (4, 5, 6)]
    groups.append((EGO_LABEL, ego))
    boxes = np.concatenate([g for _, g in groups])
    labels = np.concatenate([np.full(len(g), label) for label, g in groups])
    # later classes overwrite earlier ones and every box class is above the map classes: a maximum
    painted = paint_polygons(*box_pixels(boxes, config), labels, map_image.shape)
    return np.ascontiguousarray(np.maximum(map_image, painted).T)


def boxes_by_label(annotations: Annotations | None) -> dict[int, np.ndarray]:
    return {label: annotation_boxes(annotations, names) for label, (kind, names) in BEV_LAYERS.items()
            if kind == "box"}


def future_boxes_in_current_frame(annotations: Annotations | None, future_pose: np.ndarray) -> Annotations | None:
    """WoTE's transform of future-frame boxes into the current frame: rotate by dtheta, add (dx, dy), heading
    + dtheta (not wrapped). `future_pose` (3,) is the logged future rear-axle pose in the current frame."""
    if annotations is None or len(annotations) == 0:
        return annotations
    dx, dy, dth = (float(v) for v in future_pose)
    c, s = np.cos(dth), np.sin(dth)
    b = np.array(annotations.boxes, dtype=np.float64)
    xy = b[:, :2] @ np.array([[c, -s], [s, c]]).T + np.array([dx, dy])
    b[:, 0], b[:, 1] = xy[:, 0], xy[:, 1]
    b[:, 6] = b[:, 6] + dth
    return Annotations(b, annotations.names, annotations.velocity_3d, annotations.instance_tokens,
                       annotations.track_tokens)


def sample_future_anchor(token: str, num_entries: int, seed: int) -> int:
    """The vocabulary entry whose future ego box the world-model target shows: uniform, seeded by (seed, token).

    WoTE draws from one generator (seed 222) in caching order, which depends on the worker layout; keying the
    draw on the token keeps every scene's choice fixed whatever the order, worker count or resume point.
    """
    key = int.from_bytes(hashlib.sha256(token.encode()).digest()[:8], "little")
    return int(np.random.default_rng([seed, key]).integers(num_entries))
