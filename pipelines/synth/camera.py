"""Camera images of the synthetic world: a vectorised polygon renderer with NAVSIM's pinhole camera model.

What it computes: for each camera of the rig (the 8 nuPlan cameras, 1920 x 1080 RGB) the image of one
frame: sky and terrain (banded by elevation, the same for every camera of the level rig), sidewalks,
carparks, the paved shoulders (lighter), the lanes and intersections (darker), lane markings (white dashed
lines between lanes of one direction, a yellow centre line -- dashed on two-lane roads, double solid on wider
ones; a solid yellow line on each side of a painted median --, white edge lines, white stop lines at
signalised junctions, zebra crosswalks), the frame's objects as shaded boxes in class colours (a vehicle's
front face lighter), and a signal head hung above every lane at the far side of each signalised junction,
facing the approach, its lamp lit in the state of the lane's connectors (red; amber in the last `amber_s`
of green; green).

Camera model: NAVSIM's (navsim/visualization/camera.py `_transform_pcs_to_images`, v2 main @ 0a380a9): a
point p of the ego frame (the merged point cloud's frame, "lidar" = ego in OpenScene) is at camera
coordinates q = R^T (p - t), R = sensor2lidar_rotation (its columns are the camera's x right, y down,
z forward axes in the ego frame), t = sensor2lidar_translation, and at pixel (u, v) = (K q)[:2] / q_z,
K = cam_intrinsic; NAVSIM applies no distortion, and the images are rendered without it (the distortion
coefficients written with them are zero). A pixel (u, v) covers [u, u + 1) x [v, v + 1) (PIL's convention).

How: every surface is a planar world polygon. Under a pinhole projection straight edges stay straight, so
a polygon is drawn exactly by projecting its vertices -- after clipping it against the near plane
q_z >= near_m (Sutherland-Hodgman against one plane) -- and filling the projected polygon (Pillow). The
transforms, the culling (behind the camera, off screen, back faces), the near-plane clipping and the
painter's order (ground layers bottom-up, then objects and signal heads far to near) are array operations
over all polygons of a frame; only the fill calls run per drawn polygon. Units: metres, radians, pixels;
the city's UTM frame.
"""
from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import shapely

from pipelines.core.errors import ConfigError
from pipelines.scenes.model import CAMERA_NAMES
from .roads import RoadNetwork, offset_polyline

#: camera name -> (yaw of the optical axis in the ego frame rad, translation (x, y, z) in the ego frame m)
CAMERA_RIG: dict[str, tuple[float, tuple[float, float, float]]] = {
    "CAM_F0": (0.0, (1.9, 0.0, 1.6)), "CAM_L0": (math.radians(55), (1.7, 0.5, 1.6)),
    "CAM_L1": (math.radians(110), (0.9, 0.9, 1.6)), "CAM_L2": (math.radians(150), (-0.2, 0.7, 1.6)),
    "CAM_R0": (math.radians(-55), (1.7, -0.5, 1.6)), "CAM_R1": (math.radians(-110), (0.9, -0.9, 1.6)),
    "CAM_R2": (math.radians(-150), (-0.2, -0.7, 1.6)), "CAM_B0": (math.pi, (-1.0, 0.0, 1.6))}
#: nuPlan-like intrinsics of every camera (focal length 1545 px, principal point (960, 560)), 1920 x 1080
INTRINSICS = np.array([[1545.0, 0.0, 960.0], [0.0, 1545.0, 560.0], [0.0, 0.0, 1.0]])
IMAGE_SIZE_PX = (1920, 1080)
#: the three front cameras TransFuser-style agents stitch (CAM_L0 | CAM_F0 | CAM_R0)
FRONT_CAMERAS = ("CAM_L0", "CAM_F0", "CAM_R0")
CAMERA_SETS = {"none": (), "front": FRONT_CAMERAS, "all": CAMERA_NAMES}

# colours (RGB)
SKY_ZENITH, SKY_HORIZON = (92, 138, 204), (196, 210, 226)
TERRAIN, HAZE = (104, 118, 84), (178, 188, 194)
SIDEWALK, CARPARK, SHOULDER, LANE = (168, 166, 160), (98, 98, 102), (88, 88, 90), (66, 66, 68)
WHITE, YELLOW = (232, 232, 226), (226, 186, 40)
HOUSING, LAMP_OFF = (28, 28, 30), (52, 52, 52)
LAMP_RED, LAMP_AMBER, LAMP_GREEN = (255, 36, 30), (255, 176, 0), (40, 235, 90)
CLASS_COLOURS: dict[str, tuple[int, int, int]] = {
    "vehicle": (58, 108, 224), "pedestrian": (222, 52, 196), "bicycle": (40, 206, 206),
    "traffic_cone": (255, 130, 0), "barrier": (246, 226, 70), "czone_sign": (255, 96, 0),
    "generic_object": (150, 104, 60), "ego": (58, 108, 224)}
#: sun direction (world frame, unit) and the ambient share of the box shading
_SUN = np.array([0.35, 0.55, 0.76]) / np.linalg.norm([0.35, 0.55, 0.76])
_AMBIENT = 0.55


@dataclass(frozen=True)
class CameraConfig:
    """Renderer settings (units in the names).

    jpeg_quality: libjpeg quality of the written files; *_range_m: what is drawn around the ego (ground
    polygons whose bounding box comes this close, objects, signal heads); near_m: the near clipping plane.
    The signal head geometry: housing size (depth, width, height), the height of its centre, lamp radius.
    """

    width_px: int = IMAGE_SIZE_PX[0]
    height_px: int = IMAGE_SIZE_PX[1]
    jpeg_quality: int = 85
    ground_range_m: float = 140.0
    object_range_m: float = 100.0
    light_range_m: float = 160.0
    near_m: float = 0.5
    dash_m: float = 3.0
    dash_gap_m: float = 9.0
    line_width_m: float = 0.15
    head_size_m: tuple[float, float, float] = (0.35, 0.6, 1.5)
    head_height_m: float = 5.2
    lamp_radius_m: float = 0.2


def camera_names(which: str) -> tuple[str, ...]:
    """The cameras of a `--cameras` choice: none, front (CAM_L0, CAM_F0, CAM_R0) or all (the 8)."""
    if which not in CAMERA_SETS:
        raise ConfigError(f"cameras = {which!r}", expected="one of none, front, all",
                          fix="pass --cameras none|front|all")
    return CAMERA_SETS[which]


def camera_extrinsics(name: str) -> tuple[np.ndarray, np.ndarray]:
    """(sensor2lidar_rotation (3, 3), sensor2lidar_translation (3,)) of a rig camera.

    The rotation's columns are the camera axes (x right, y down, z forward) in the ego frame; the cameras
    look horizontally (no pitch or roll)."""
    yaw, trans = CAMERA_RIG[name]
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    return np.stack([right, down, fwd], axis=1), np.asarray(trans, dtype=np.float64)


def project_points(points: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
                   intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NAVSIM's projection of ego-frame points into a camera.

    Args:
        points: (N, 3) ego frame; rotation (3, 3), translation (3,): sensor2lidar_*; intrinsics: (3, 3).
    Returns:
        (N, 2) pixel coordinates (u right, v down) and (N,) camera depth q_z (the point is in front if > 0).
    """
    q = (np.asarray(points, dtype=np.float64) - translation) @ rotation  # (N, 3) = R^T (p - t), row-wise
    z = q[:, 2]
    k = q @ intrinsics.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = k[:, :2] / z[:, None]
    return uv, z


# ------------------------------------------------------------------------------------------- polygon soups
@dataclass(frozen=True)
class PolygonSoup:
    """Polygons in one array (CSR layout): polygon i has vertices verts[offsets[i]:offsets[i + 1]].

    verts: (V, 3) world x, y, z; offsets: (P + 1,) int64; colours: (P, 3) uint8;
    bbox: (P, 4) xmin, ymin, xmax, ymax of each polygon (for culling by distance).
    """

    verts: np.ndarray
    offsets: np.ndarray
    colours: np.ndarray
    bbox: np.ndarray

    @staticmethod
    def build(polys: list[np.ndarray], colours: list[tuple[int, int, int]]) -> "PolygonSoup":
        """From a list of (n_i, 2) ground (z = 0) or (n_i, 3) polygons, n_i >= 3, and their colours."""
        polys = [np.asarray(p, dtype=np.float64) for p in polys]
        polys3 = [p if p.shape[1] == 3 else np.concatenate([p, np.zeros((len(p), 1))], axis=1) for p in polys]
        counts = np.array([len(p) for p in polys3], dtype=np.int64)
        verts = np.concatenate(polys3) if polys3 else np.zeros((0, 3))
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        bbox = np.array([[p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()] for p in polys3]
                        ).reshape(-1, 4)
        return PolygonSoup(verts, offsets, np.asarray(colours, dtype=np.uint8).reshape(-1, 3), bbox)

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def select(self, keep: np.ndarray) -> "PolygonSoup":
        """The polygons where the (P,) mask `keep` is True, in their order."""
        sel = np.nonzero(keep)[0]
        counts = self.offsets[sel + 1] - self.offsets[sel]
        new_off = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        idx = np.repeat(self.offsets[sel] - new_off[:-1], counts) + np.arange(int(new_off[-1]))
        return PolygonSoup(self.verts[idx], new_off, self.colours[sel], self.bbox[sel])


#: polygons are simplified to this tolerance (Douglas-Peucker): the fill cost grows with the vertex count
SIMPLIFY_M = 0.03


def _rings(geom: shapely.Geometry, tolerance_m: float = SIMPLIFY_M) -> list[np.ndarray]:
    """Exterior rings (n, 2), without the closing point, of a (multi)polygon, simplified."""
    geom = shapely.simplify(geom, tolerance_m)
    parts = getattr(geom, "geoms", [geom])
    return [np.asarray(g.exterior.coords)[:-1] for g in parts if g.geom_type == "Polygon" and not g.is_empty
            and len(g.exterior.coords) >= 4]


def _band(xy: np.ndarray, heading: np.ndarray, left_m: float, right_m: float) -> np.ndarray:
    """(2M', 2) polygon of the strip between the offsets `right_m` < `left_m` of a polyline (M, 2) with headings
    (M,), on the polyline's vertices that survive a Douglas-Peucker simplification to SIMPLIFY_M."""
    kept = np.asarray(shapely.simplify(shapely.LineString(xy), SIMPLIFY_M).coords)
    idx = np.unique(np.argmin(np.linalg.norm(xy[:, None] - kept[None], axis=-1), axis=0))
    xy, heading = xy[idx], heading[idx]
    return np.concatenate([offset_polyline(xy, heading, left_m), offset_polyline(xy, heading, right_m)[::-1]])


def _dashes(xy: np.ndarray, s: np.ndarray, offset_m: float, half_width_m: float, dash_m: float,
            gap_m: float) -> list[np.ndarray]:
    """Quads (4, 2) of a dashed line at lateral `offset_m` of the polyline xy (M, 2) with arc length s (M,)."""
    starts = np.arange(0.5 * gap_m, s[-1] - dash_m, dash_m + gap_m)
    if len(starts) == 0:
        return []
    a, b = starts, starts + dash_m
    d = np.diff(xy, axis=0)
    h_seg = np.arctan2(d[:, 1], d[:, 0])
    pa = np.stack([np.interp(a, s, xy[:, 0]), np.interp(a, s, xy[:, 1])], 1)
    pb = np.stack([np.interp(b, s, xy[:, 0]), np.interp(b, s, xy[:, 1])], 1)
    ha = h_seg[np.clip(np.searchsorted(s, a) - 1, 0, len(h_seg) - 1)]
    hb = h_seg[np.clip(np.searchsorted(s, b) - 1, 0, len(h_seg) - 1)]
    na = np.stack([-np.sin(ha), np.cos(ha)], 1)
    nb = np.stack([-np.sin(hb), np.cos(hb)], 1)
    o0, o1 = offset_m - half_width_m, offset_m + half_width_m
    quads = np.stack([pa + o0 * na, pb + o0 * nb, pb + o1 * nb, pa + o1 * na], axis=1)  # (D, 4, 2)
    return list(quads)


@dataclass(frozen=True)
class SceneGeometry:
    """What the cameras see of one network: the static ground polygons (layer order) and the signal heads.

    ground: the soup, drawn in order; head_xy (H, 2), head_heading (H,) the approach lane's heading (the
    head faces the opposite way, towards the approaching traffic), head_connector (H,) the connector whose
    light state the head shows.
    """

    net: RoadNetwork
    ground: PolygonSoup
    head_xy: np.ndarray
    head_heading: np.ndarray
    head_connector: np.ndarray


def scene_geometry(net: RoadNetwork, cfg: CameraConfig = CameraConfig()) -> SceneGeometry:
    """The camera scene of a network (built once per network and configuration, cached on the network)."""
    cache = net.__dict__.setdefault("_camera_scenes", {})
    if cfg not in cache:
        cache[cfg] = _build_scene(net, cfg)
    return cache[cfg]


def _build_scene(net: RoadNetwork, cfg: CameraConfig) -> SceneGeometry:
    polys: list[np.ndarray] = []
    cols: list[tuple[int, int, int]] = []

    def add(rings: list[np.ndarray], colour: tuple[int, int, int]) -> None:
        polys.extend(rings)
        cols.extend([colour] * len(rings))

    rbs = [rb for rb in net.roadblocks.values() if rb.kind == "roadblock"]
    for f in sorted(net.walkways):
        add(_rings(net.walkways[f]), SIDEWALK)
    for f in sorted(net.carparks):
        add(_rings(net.carparks[f][0]), CARPARK)
    shoulder, median = net.config.shoulder_width_m, net.config.median_width_m
    for rb in rbs:  # the shoulder strip beside the rightmost lane (paved to the kerb), then the lanes
        last = net.lanes[rb.lane_fids[-1]]
        add([_band(last.xy, last.heading, -0.5 * last.width_m + 0.01, -0.5 * last.width_m - shoulder)], SHOULDER)
        add(_rings(shapely.union_all([net.lanes[f].polygon() for f in rb.lane_fids])), LANE)  # with the median
    for f in sorted(net.intersections):
        add(_rings(net.intersections[f].polygon), LANE)
    hw = 0.5 * cfg.line_width_m
    for rb in rbs:
        group = [net.lanes[f] for f in rb.lane_fids]
        for i, ln in enumerate(group):
            half = 0.5 * ln.width_m
            if i > 0:  # between two lanes of one direction
                add(_dashes(ln.xy, ln.s, half, hw, cfg.dash_m, cfg.dash_gap_m), WHITE)
            elif ln.oncoming_fid is not None and median > 0.0:  # a median: a solid yellow line on each side
                add([_band(ln.xy, ln.heading, half + hw, half - hw)], YELLOW)
            elif ln.oncoming_fid is not None and ln.fid < ln.oncoming_fid:  # the centre line, once per road
                if len(group) == 1:
                    add(_dashes(ln.xy, ln.s, half, hw, cfg.dash_m, cfg.dash_gap_m), YELLOW)
                else:
                    add([_band(ln.xy, ln.heading, half - 0.06, half - 0.06 - 2 * hw),
                         _band(ln.xy, ln.heading, half + 0.06 + 2 * hw, half + 0.06)], YELLOW)
            if i == len(group) - 1:  # the road edge
                add([_band(ln.xy, ln.heading, -half + hw, -half - hw)], WHITE)
    for f in sorted(net.stops):
        _, lane_fid, _ = net.stops[f]
        ln = net.lanes[lane_fid]
        e, h = ln.xy[-1], ln.heading[-1]
        t, n = np.array([math.cos(h), math.sin(h)]), np.array([-math.sin(h), math.cos(h)])
        w = 0.5 * ln.width_m
        add([np.stack([e - 0.5 * t - w * n, e - w * n, e + w * n, e - 0.5 * t + w * n])], WHITE)
    cw_half = 0.5 * net.config.crosswalk_width_m
    for f in sorted(net.crosswalks):
        cw = net.crosswalks[f]
        span = np.linalg.norm(cw.b - cw.a)
        u = (cw.b - cw.a) / span
        t = np.array([-u[1], u[0]])
        c = 0.5 * (cw.a + cw.b)
        half_road = 0.5 * span - 1.5
        stripes = [np.stack([c + (k - 0.25) * u - cw_half * t, c + (k + 0.25) * u - cw_half * t,
                             c + (k + 0.25) * u + cw_half * t, c + (k - 0.25) * u + cw_half * t])
                   for k in np.arange(-half_road + 0.4, half_road - 0.3, 1.0)]
        add(stripes, WHITE)
    ground = PolygonSoup.build(polys, cols)
    # signal heads: one per lit approach lane, above the lane's line at the far side of the junction
    hxy, hh, hc = [], [], []
    for f in sorted(net.stops):
        _, lane_fid, _ = net.stops[f]
        ln = net.lanes[lane_fid]
        lit = [c for c in ln.successors if net.lanes[c].lit]
        if not lit:
            continue
        conn = next((c for c in lit if net.lanes[c].turn == "straight"), lit[0])
        e, h = ln.xy[-1], float(ln.heading[-1])
        t = np.array([math.cos(h), math.sin(h)])
        ring = np.asarray(net.intersections[net.lanes[conn].intersection_fid].polygon.exterior.coords)
        depth = float(np.clip(np.max((ring - e) @ t), 12.0, 60.0))
        hxy.append(e + depth * t)
        hh.append(h)
        hc.append(conn)
    return SceneGeometry(net=net, ground=ground, head_xy=np.asarray(hxy, dtype=np.float64).reshape(-1, 2),
                         head_heading=np.asarray(hh, dtype=np.float64), head_connector=np.asarray(hc, dtype=np.int64))


# ------------------------------------------------------------------------------------------- per frame
def box_faces(xy: np.ndarray, yaw: np.ndarray, size: np.ndarray, z0: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """The five visible-side faces (front +x, left +y, back -x, right -y, top) of B upright boxes.

    Args:
        xy: (B, 2) centres; yaw: (B,); size: (B, 3) length, width, height; z0: (B,) bottom height.
    Returns:
        (B, 5, 4, 3) face vertices (counter-clockwise seen from outside) and (B, 5, 3) outward unit normals.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    fx, fy = np.stack([c, s], -1), np.stack([-s, c], -1)  # (B, 2) box axes
    hl, hw = 0.5 * size[:, 0:1], 0.5 * size[:, 1:2]
    sx = np.array([1.0, -1.0, -1.0, 1.0])  # bottom corners (+,+), (-,+), (-,-), (+,-)
    sy = np.array([1.0, 1.0, -1.0, -1.0])
    corners = xy[:, None] + (sx[None, :, None] * hl[:, :, None]) * fx[:, None] \
        + (sy[None, :, None] * hw[:, :, None]) * fy[:, None]  # (B, 4, 2)
    B = len(xy)
    bot = np.concatenate([corners, np.broadcast_to(z0[:, None, None], (B, 4, 1))], -1)  # (B, 4, 3)
    top = bot.copy()
    top[..., 2] += size[:, 2:3]
    # side k joins corners (k-1, k) -> front uses (3, 0) [+x], left (0, 1) [+y], back (1, 2), right (2, 3)
    pairs = ((3, 0), (0, 1), (1, 2), (2, 3))
    faces = np.empty((B, 5, 4, 3))
    for k, (i, j) in enumerate(pairs):
        faces[:, k] = np.stack([bot[:, i], bot[:, j], top[:, j], top[:, i]], 1)
    faces[:, 4] = top
    z = np.zeros((B, 1))
    normals = np.stack([np.concatenate([fx, z], -1), np.concatenate([fy, z], -1), np.concatenate([-fx, z], -1),
                        np.concatenate([-fy, z], -1), np.broadcast_to([0.0, 0.0, 1.0], (B, 3))], 1)
    return faces, normals


def _shade(colour: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 colours of faces with (..., 3) normals lit by the sun (Lambert + ambient)."""
    k = _AMBIENT + (1.0 - _AMBIENT) * np.clip(normals @ _SUN, 0.0, 1.0)
    return np.clip(np.asarray(colour, dtype=np.float64) * k[..., None], 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class FramePolygons:
    """The movable part of one frame: object and signal-head faces (world frame), grouped by item.

    verts (V, 3), offsets (P + 1,), colours (P, 3) uint8, normals (P, 3) for back-face culling, item (P,)
    index of the item (box or head) a face belongs to, item_xyz (I, 3) item centres for the depth order.
    Faces of one item are stored in drawing order (a head's housing before its lamps).
    """

    verts: np.ndarray
    offsets: np.ndarray
    colours: np.ndarray
    normals: np.ndarray
    item: np.ndarray
    item_xyz: np.ndarray


def light_colour(net: RoadNetwork, connector_fid: int, t_s: float) -> tuple[int, int, int]:
    """The lamp of a lit connector at time t: red, amber (the last `amber_s` before red) or green."""
    red, until_red = net.light_state(int(connector_fid), t_s)
    if red:
        return LAMP_RED
    return LAMP_AMBER if until_red <= net.config.amber_s else LAMP_GREEN


def frame_polygons(scene: SceneGeometry, ego_xy: np.ndarray, objects: dict[str, np.ndarray], t_s: float,
                   cfg: CameraConfig) -> FramePolygons:
    """Object boxes (within object_range_m) and signal heads (within light_range_m) of a frame.

    Args:
        objects: arrays over N objects in the world frame: xy (N, 2), yaw (N,), size (N, 3), name (N,).
    """
    ex, ey = float(ego_xy[0]), float(ego_xy[1])
    n_obj = len(objects["yaw"])
    if n_obj:
        near = np.hypot(objects["xy"][:, 0] - ex, objects["xy"][:, 1] - ey) < cfg.object_range_m
    else:
        near = np.zeros(0, dtype=bool)
    oxy, oyaw, osize = objects["xy"][near], objects["yaw"][near], objects["size"][near]
    names = np.asarray(objects["name"], dtype=object)[near]
    faces, normals = box_faces(oxy, oyaw, osize, np.zeros(len(oxy)))  # (B, 5, 4, 3), (B, 5, 3)
    base = np.array([CLASS_COLOURS.get(str(nm), CLASS_COLOURS["generic_object"]) for nm in names],
                    dtype=np.float64).reshape(-1, 3)
    col = _shade(base[:, None, :], normals)  # (B, 5, 3)
    veh = names == "vehicle"
    col[veh, 0] = np.clip(col[veh, 0].astype(np.float64) * 0.6 + 100, 0, 255).astype(np.uint8)  # lighter front
    verts = [faces.reshape(-1, 3)]
    counts = [np.full(5 * len(oxy), 4)]
    colours = [col.reshape(-1, 3)]
    norms = [normals.reshape(-1, 3)]
    items = [np.repeat(np.arange(len(oxy)), 5)]
    item_xyz = [np.concatenate([oxy, 0.5 * osize[:, 2:3]], 1)]
    # signal heads: housing (4 sides + top) then the three lamps on the face towards the approach
    hd = np.hypot(scene.head_xy[:, 0] - ex, scene.head_xy[:, 1] - ey) < cfg.light_range_m
    hxy, hh, hconn = scene.head_xy[hd], scene.head_heading[hd], scene.head_connector[hd]
    H = len(hxy)
    if H:
        size = np.broadcast_to(np.asarray(cfg.head_size_m), (H, 3))
        z0 = np.full(H, cfg.head_height_m - 0.5 * cfg.head_size_m[2])
        hf, hn = box_faces(hxy, hh, size, z0)
        hcol = _shade(np.asarray(HOUSING, dtype=np.float64)[None, None], hn)
        ang = np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False)
        t = np.stack([np.cos(hh), np.sin(hh), np.zeros(H)], 1)  # (H, 3) approach heading
        lat = np.stack([-np.sin(hh), np.cos(hh), np.zeros(H)], 1)
        up = np.array([0.0, 0.0, 1.0])
        face_c = np.concatenate([hxy, np.full((H, 1), cfg.head_height_m)], 1) - (0.5 * cfg.head_size_m[0] + 0.02) * t
        r = cfg.lamp_radius_m
        dz = np.array([1.0, 0.0, -1.0]) * (2.2 * r)  # red top, amber middle, green bottom
        ring = r * (np.cos(ang)[:, None, None] * lat[None] + np.sin(ang)[:, None, None] * up)  # (8, H, 3)
        lamps = face_c[None, :, None] + dz[:, None, None, None] * up + ring.transpose(1, 0, 2)[None]  # (3, H, 8, 3)
        states = [light_colour(scene.net, c, t_s) for c in hconn]
        lamp_col = np.array([[s if s == on else LAMP_OFF for s in states]
                             for on in (LAMP_RED, LAMP_AMBER, LAMP_GREEN)], dtype=np.uint8)  # (3, H, 3)
        n_items = len(oxy)
        for h in range(H):  # per head: 5 housing faces, 3 lamps (a handful of heads per frame)
            verts += [hf[h].reshape(-1, 3), lamps[:, h].reshape(-1, 3)]
            counts += [np.full(5, 4), np.full(3, 8)]
            colours += [hcol[h], lamp_col[:, h]]
            norms += [hn[h], np.repeat(-t[h][None], 3, 0)]
            items.append(np.full(8, n_items + h))
        item_xyz.append(np.concatenate([hxy, np.full((H, 1), cfg.head_height_m)], 1))
    counts_a = np.concatenate(counts).astype(np.int64)
    return FramePolygons(verts=np.concatenate(verts).reshape(-1, 3),
                         offsets=np.concatenate([[0], np.cumsum(counts_a)]).astype(np.int64),
                         colours=np.concatenate(colours).reshape(-1, 3).astype(np.uint8),
                         normals=np.concatenate(norms).reshape(-1, 3), item=np.concatenate(items).astype(np.int64),
                         item_xyz=np.concatenate(item_xyz).reshape(-1, 3))


def clip_near_soup(q: np.ndarray, offsets: np.ndarray, near: float) -> tuple[np.ndarray, np.ndarray]:
    """Sutherland-Hodgman clip of P polygons at once against the plane q_z >= near.

    Every vertex is kept when in front and followed by the crossing point of its edge to the next vertex when
    that edge crosses the plane (the one-plane Sutherland-Hodgman rule, vertex order kept).

    Args:
        q: (V, 3) camera-frame vertices; offsets: (P + 1,) CSR offsets, every polygon with >= 1 vertex.
    Returns:
        (V', 3) clipped vertices and their (P + 1,) offsets; a polygon wholly behind the plane has 0 vertices,
        one wholly in front keeps its vertices bit for bit.
    """
    nxt = np.arange(len(q)) + 1
    nxt[offsets[1:] - 1] = offsets[:-1]  # the last vertex of a polygon joins its first
    z, zn = q[:, 2], q[nxt, 2]
    inside = z >= near
    cut = inside != (zn >= near)
    out = np.empty((len(q), 2, 3))
    out[:, 0] = q
    t = (near - z[cut]) / (zn[cut] - z[cut])
    out[cut, 1] = q[cut] + t[:, None] * (q[nxt[cut]] - q[cut])
    keep = np.stack([inside, cut], axis=1)  # (V, 2): the vertex itself, then its crossing point
    per_vertex = keep.sum(axis=1)
    new_counts = np.add.reduceat(per_vertex, offsets[:-1]) if len(offsets) > 1 else np.zeros(0, np.int64)
    return out[keep], np.concatenate([[0], np.cumsum(new_counts)]).astype(np.int64)


def clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of one polygon against the plane q_z >= near (`clip_near_soup` of one).

    Args:
        poly: (n, 3) camera-frame vertices. Returns: (m, 3), m = 0 when nothing is in front.
    """
    poly = np.asarray(poly, dtype=np.float64)
    return clip_near_soup(poly, np.array([0, len(poly)], dtype=np.int64), near)[0]


#: steps of the sky's and the terrain's colour blends
BACKGROUND_LEVELS = 16


@lru_cache(maxsize=8)
def background_runs(width: int, height: int, camera_height_m: float
                    ) -> tuple[tuple[int, int, tuple[int, int, int]], ...]:
    """The sky (a gradient by elevation) and the terrain (hazy with distance) of a level camera, as row runs.

    The rig's cameras look horizontally, so the horizon is the row through the principal point and the
    background of a row is taken at the image's centre column: the elevation of row v (pixel centre v + 0.5)
    is atan(-(v + 0.5 - c_y) / f_y); above the horizon the sky blends from SKY_HORIZON to SKY_ZENITH over
    0.6 rad, below it the terrain blends into HAZE over a 1500 m slant range from a camera at
    `camera_height_m`, both blends in BACKGROUND_LEVELS steps (bands a few colour levels apart: a few dozen
    row fills per image instead of a per-pixel image copied per frame). Returns:
        ((v0, v1, colour), ...): rows v0 <= v < v1 share an RGB colour; the runs tile 0..height in order.
    """
    fy, cy = INTRINSICS[1, 1], INTRINSICS[1, 2]
    down = (np.arange(height) + 0.5 - cy) / fy  # (H,) camera y of the centre column's ray at z = 1
    dz = -down / np.sqrt(1.0 + down ** 2)  # (H,) ego-frame z of the unit ray
    elev = np.arcsin(np.clip(dz, -1.0, 1.0))
    sky = np.round(np.clip(elev / 0.6, 0, 1) * BACKGROUND_LEVELS)[:, None] / BACKGROUND_LEVELS
    colour = (1 - sky) * np.asarray(SKY_HORIZON) + sky * np.asarray(SKY_ZENITH)
    ground = dz < -1e-6
    with np.errstate(divide="ignore"):
        dist = np.where(ground, camera_height_m / np.maximum(-dz, 1e-9), np.inf)
    haze = np.round(np.clip(dist / 1500.0, 0, 1) * BACKGROUND_LEVELS)[:, None] / BACKGROUND_LEVELS
    colour = np.where(ground[:, None], (1 - haze) * np.asarray(TERRAIN) + haze * np.asarray(HAZE), colour)
    rows = colour.astype(np.uint8)
    change = np.nonzero(np.any(rows[1:] != rows[:-1], axis=1))[0] + 1
    bounds = np.concatenate([[0], change, [height]]).tolist()
    return tuple((a, b, tuple(rows[a].tolist())) for a, b in zip(bounds[:-1], bounds[1:]))


def _background(width: int, height: int, camera_height_m: float):
    """A new PIL RGB image holding the background (`background_runs`): created filled with the colour of the
    tallest run (one pass; an image created without a colour is zeroed, a pass more), the other runs pasted."""
    from PIL import Image

    runs = background_runs(width, height, camera_height_m)
    tallest = max(range(len(runs)), key=lambda k: runs[k][1] - runs[k][0])
    img = Image.new("RGB", (width, height), runs[tallest][2])
    for k, (v0, v1, colour) in enumerate(runs):
        if k != tallest:
            img.paste(colour, (0, v0, width, v1))
    return img


@contextmanager
def image_memory_reuse(n_images: int):
    """Inside the block, Pillow keeps the memory of up to `n_images` freed images (its block cache) for the
    next ones: a new 1920 x 1080 image then takes a freed image's pages instead of faulting in 8 MB of fresh
    ones, which costs more than rendering the image (measured: about 8 ms of the 10 ms a background took on a
    loaded 2-core machine). Use it around a loop that renders and drops images, with n_images >= the images
    alive at once; on exit Pillow's setting is restored (and the cached memory released).
    """
    from PIL import Image

    before = Image.core.get_blocks_max()
    Image.core.set_blocks_max(max(before, int(n_images)))
    try:
        yield
    finally:
        Image.core.set_blocks_max(before)


def _draw_polygons(draw, q: np.ndarray, offsets: np.ndarray, colours: np.ndarray,
                   intrinsics: np.ndarray, near: float, width: int, height: int) -> int:
    """Project camera-frame polygons (CSR: q (V, 3), offsets (P + 1,), colours (P, 3) uint8) and fill them in
    order; returns the number of polygons drawn.

    Culled first, as array operations: polygons wholly behind the near plane or wholly beyond one side plane
    of the view frustum (the side planes pass through the camera centre, so "every vertex beyond one side
    plane" is a linear test that holds for vertices behind the camera too). The rest are clipped at the near
    plane (`clip_near_soup`) and projected together; only the fills run per polygon."""
    P = len(offsets) - 1
    if P == 0:
        return 0
    starts = offsets[:-1]
    z = q[:, 2]
    fx, cx, fy, cy = intrinsics[0, 0], intrinsics[0, 2], intrinsics[1, 1], intrinsics[1, 2]
    xu, yv = fx * q[:, 0] + intrinsics[0, 1] * q[:, 1], fy * q[:, 1]
    outside = (np.maximum.reduceat(xu + cx * z, starts) < 0) | (np.minimum.reduceat(xu + (cx - width) * z, starts) > 0) \
        | (np.maximum.reduceat(yv + cy * z, starts) < 0) | (np.minimum.reduceat(yv + (cy - height) * z, starts) > 0)
    visible = (np.maximum.reduceat(z, starts) >= near) & ~outside
    sel = np.nonzero(visible)[0]
    if len(sel) == 0:
        return 0
    counts = offsets[sel + 1] - offsets[sel]
    sub_off = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    idx = np.repeat(offsets[sel] - sub_off[:-1], counts) + np.arange(int(sub_off[-1]))
    c, c_off = clip_near_soup(q[idx], sub_off, near)
    uv = np.stack([(fx * c[:, 0] + intrinsics[0, 1] * c[:, 1]) / c[:, 2] + cx, fy * c[:, 1] / c[:, 2] + cy], 1)
    flat = uv.ravel().tolist()
    bounds = (2 * c_off).tolist()
    cols = [tuple(x) for x in colours[sel].tolist()]
    drawn = 0
    for i in range(len(sel)):
        a, b = bounds[i], bounds[i + 1]
        if b - a >= 6:  # >= 3 vertices in front of the near plane
            draw.polygon(flat[a:b], fill=cols[i])
            drawn += 1
    return drawn


def camera_views(scene: SceneGeometry, ego_pose: np.ndarray, objects: dict[str, np.ndarray], t_s: float,
                 names: tuple[str, ...], cfg: CameraConfig = CameraConfig()
                 ) -> dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """What each camera of one frame draws, in the camera frame and in painter's order (`render_frame`).

    Args: as `render_frame`.
    Returns:
        camera name -> [(q (V, 3) camera-frame vertices, offsets (P + 1,), colours (P, 3) uint8), ...]: the
        ground polygons within ground_range_m (layer order), then the object and signal-head faces that face
        the camera (far items first, an item's faces in their order); not yet culled or clipped.
    """
    ex, ey, yaw = (float(x) for x in ego_pose[:3])
    c, s = math.cos(yaw), math.sin(yaw)
    r_ego = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # ego -> world rotation
    origin = np.array([ex, ey, 0.0])
    g = scene.ground
    R = cfg.ground_range_m
    ground = g.select((g.bbox[:, 0] < ex + R) & (g.bbox[:, 2] > ex - R) & (g.bbox[:, 1] < ey + R)
                      & (g.bbox[:, 3] > ey - R))
    fp = frame_polygons(scene, np.array([ex, ey]), objects, t_s, cfg)
    starts = fp.offsets[:-1]
    counts = np.diff(fp.offsets)
    centroid = np.add.reduceat(fp.verts, starts, axis=0) / counts[:, None] if len(starts) else np.zeros((0, 3))
    out = {}
    for name in names:
        rot, trans = camera_extrinsics(name)
        m = rot.T @ r_ego.T  # world -> camera rotation: q = R^T (R_ego^T (p - origin) - t)
        cam_w = origin + r_ego @ trans  # camera centre in the world
        views = [((ground.verts - cam_w) @ m.T, ground.offsets, ground.colours)]
        if len(starts):
            facing = np.einsum("pk,pk->p", fp.normals, cam_w - centroid) > 0.0
            dist = np.linalg.norm(fp.item_xyz - cam_w, axis=1)[fp.item]  # (P,) depth of each face's item
            order = np.lexsort((np.arange(len(starts)), -dist))  # far items first, an item's faces in order
            order = order[facing[order]]
            sub_counts = counts[order]
            sub_off = np.concatenate([[0], np.cumsum(sub_counts)]).astype(np.int64)
            idx = np.repeat(fp.offsets[order] - sub_off[:-1], sub_counts) + np.arange(int(sub_off[-1]))
            views.append(((fp.verts[idx] - cam_w) @ m.T, sub_off, fp.colours[order]))
        out[name] = views
    return out


def render_frame(scene: SceneGeometry, ego_pose: np.ndarray, objects: dict[str, np.ndarray], t_s: float,
                 names: tuple[str, ...], cfg: CameraConfig = CameraConfig()) -> dict:
    """Render the cameras `names` of one frame.

    Args:
        scene: the network's camera scene (`scene_geometry`).
        ego_pose: (3,) global rear-axle x, y, heading.
        objects: the frame's objects in the world frame (xy (N, 2), yaw (N,), size (N, 3), name (N,)).
        t_s: simulation time of the frame (signal states).
        names: camera names (keys of CAMERA_RIG).
    Returns:
        camera name -> PIL RGB image of cfg.width_px x cfg.height_px (a new image per call; render many
        inside `image_memory_reuse`).
    """
    from PIL import ImageDraw

    out = {}
    for name, views in camera_views(scene, ego_pose, objects, t_s, names, cfg).items():
        img = _background(cfg.width_px, cfg.height_px, CAMERA_RIG[name][1][2])
        draw = ImageDraw.Draw(img)
        for q, offsets, colours in views:
            _draw_polygons(draw, q, offsets, colours, INTRINSICS, cfg.near_m, cfg.width_px, cfg.height_px)
        out[name] = img
    return out
