"""Camera images of the synthetic world (pipelines/synth/camera.py): NAVSIM's projection, known pixels."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from pipelines.core.geometry import local_to_global
from pipelines.synth import camera as cam
from pipelines.synth.roads import NetworkConfig
from pipelines.synth.stage import network_for
from pipelines.synth.traffic import EGO_FRONT_M

NET = network_for("us-ma-boston", 5, NetworkConfig(grid_nodes_x=3, grid_nodes_y=3))
NO_OBJECTS = {"xy": np.zeros((0, 2)), "yaw": np.zeros(0), "size": np.zeros((0, 3)), "name": np.zeros(0, dtype=object)}


def navsim_lidar2img(points: np.ndarray, rotation: np.ndarray, translation: np.ndarray, intrinsic: np.ndarray):
    """NAVSIM's `_transform_pcs_to_images` (navsim/visualization/camera.py), written out as it computes it."""
    lidar2cam_r = np.linalg.inv(rotation)
    lidar2cam_t = translation @ lidar2cam_r.T
    lidar2cam_rt = np.eye(4)
    lidar2cam_rt[:3, :3] = lidar2cam_r.T
    lidar2cam_rt[3, :3] = -lidar2cam_t
    viewpad = np.eye(4)
    viewpad[:3, :3] = intrinsic
    lidar2img = viewpad @ lidar2cam_rt.T
    pc = (lidar2img @ np.concatenate([points, np.ones((len(points), 1))], 1).T).T
    return pc[:, :2] / np.maximum(pc[:, 2:3], 1e-3), pc[:, 2] > 1e-3


@pytest.mark.parametrize("name", cam.CAMERA_RIG)
def test_projection_is_navsims(name):
    pts = np.random.default_rng(0).uniform([-40, -40, -1], [40, 40, 6], (500, 3))
    rot, trans = cam.camera_extrinsics(name)
    uv, z = cam.project_points(pts, rot, trans, cam.INTRINSICS)
    ref, front = navsim_lidar2img(pts, rot, trans, cam.INTRINSICS)
    assert np.array_equal(z > 1e-3, front)
    assert np.allclose(uv[front], ref[front], atol=1e-6)
    assert np.allclose(rot.T @ rot, np.eye(3)) and np.isclose(np.linalg.det(rot), 1.0)


def _straight_lane():
    """A rightmost straight lane of >= 80 m (the ego drives on it, 10 m from its start)."""
    for ln in NET.lanes.values():
        if ln.kind == "lane" and ln.right_fid is None and ln.length > 80 and np.abs(ln.curvature).max() < 1e-3:
            return ln
    pytest.skip("no straight lane in this network")


def _pose_on(ln, s: float) -> np.ndarray:
    i = int(np.searchsorted(ln.s, s))
    return np.array([ln.xy[i, 0], ln.xy[i, 1], ln.heading[i]])


def _pixel(image, ego, point_ego: np.ndarray, name: str = "CAM_F0") -> np.ndarray:
    rot, trans = cam.camera_extrinsics(name)
    (u, v), = cam.project_points(point_ego[None], rot, trans, cam.INTRINSICS)[0]
    return np.asarray(image)[int(np.floor(v)), int(np.floor(u))].astype(int)


def test_lane_line_and_box_land_on_their_pixels():
    """A point on the road edge line 10 m ahead shows the line's white; the rear face of a car 15 m ahead
    shows the car's shaded class colour at the projection of its centre and its top corner, and the sky just
    above that corner."""
    ln = _straight_lane()
    ego = _pose_on(ln, 10.0)
    car_local = np.array([[15.0 + EGO_FRONT_M, 0.0, 0.0]])
    car = local_to_global(car_local, ego)[0]
    size = np.array([4.6, 1.9, 1.6])
    objects = {"xy": car[None, :2], "yaw": car[None, 2:3].ravel(), "size": size[None], "name": np.array(["vehicle"], dtype=object)}
    img = cam.render_frame(cam.scene_geometry(NET), ego, objects, 0.0, ("CAM_F0",))["CAM_F0"]
    assert img.size == (1920, 1080) and img.mode == "RGB"
    line = np.array([10.0, -0.5 * ln.width_m, 0.0])  # the edge line's centre, 10 m ahead of the rear axle
    assert np.array_equal(_pixel(img, ego, line), cam.WHITE)
    lane = np.array([10.0, 0.8, 0.0])
    assert np.array_equal(_pixel(img, ego, lane), cam.LANE)
    rear = car_local[0, 0] - 0.5 * size[0]
    shaded = cam._shade(np.asarray(cam.CLASS_COLOURS["vehicle"], float), np.array([-1.0, 0.0, 0.0]))
    assert np.array_equal(_pixel(img, ego, np.array([rear, 0.0, 0.8])), shaded)
    # the top-left corner of the rear face: inside (a little below and right) is the car, outside is sky
    rot, trans = cam.camera_extrinsics("CAM_F0")
    (u, v), = cam.project_points(np.array([[rear, 0.5 * size[1], size[2]]]), rot, trans, cam.INTRINSICS)[0]
    a = np.asarray(img).astype(int)
    assert np.array_equal(a[int(v) + 3, int(u) + 3], shaded)
    assert a[int(v) - 3, int(u) - 3, 2] > 150  # sky


def _stopped_before_red_light():
    """(ego pose 15 m before a lit stop line, its straight connector, a red time, a green time)."""
    for f in sorted(NET.stops):
        _, lane_fid, _ = NET.stops[f]
        ln = NET.lanes[lane_fid]
        conns = [c for c in ln.successors if NET.lanes[c].lit and NET.lanes[c].turn == "straight"]
        if not conns or ln.length < 40 or np.abs(ln.curvature[-40:]).max() > 1e-3:
            continue
        ts = np.arange(0.0, 60.0, 0.5)
        states = [NET.light_state(conns[0], t) for t in ts]
        red = next(t for t, (r, _) in zip(ts, states) if r)
        green = next(t for t, (r, until) in zip(ts, states) if not r and until > NET.config.amber_s + 1)
        return _pose_on(ln, ln.length - 15.0 - EGO_FRONT_M), conns[0], red, green
    pytest.skip("no straight lit approach")


def _stitched(images: dict) -> np.ndarray:
    """TransFuser's camera feature: crop L0/R0 [28:-28, 416:-416] and F0 [28:-28], stitch, resize 1024 x 256."""
    a = {k: np.asarray(v) for k, v in images.items()}
    st = np.concatenate([a["CAM_L0"][28:-28, 416:-416], a["CAM_F0"][28:-28], a["CAM_R0"][28:-28, 416:-416]], 1)
    assert st.shape == (1024, 4096, 3)
    return np.asarray(Image.fromarray(st).resize((1024, 256), Image.BILINEAR)).astype(int)


def test_signal_head_shows_the_lane_state():
    """The head above the ego's lane, at the far side of the junction, lights its red lamp (top) while the
    lane's connector is red and its green lamp (bottom) while green, at the pixels its lamps project to;
    the lamps and lane markings ahead survive TransFuser's crop and resize."""
    ego, conn, t_red, t_green = _stopped_before_red_light()
    scene = cam.scene_geometry(NET)
    (k,) = np.nonzero(scene.head_connector == conn)[0][:1]
    cfg = cam.CameraConfig()
    h = scene.head_heading[k]
    face = np.concatenate([scene.head_xy[k], [cfg.head_height_m]]) \
        - (0.5 * cfg.head_size_m[0] + 0.02) * np.array([np.cos(h), np.sin(h), 0.0])
    lamp_world = face[None] + np.outer([1.0, -1.0], [0.0, 0.0, 2.2 * cfg.lamp_radius_m])  # red, green centres
    c, s = np.cos(ego[2]), np.sin(ego[2])
    d = lamp_world[:, :2] - ego[:2]
    lamp_ego = np.c_[c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], lamp_world[:, 2]]
    for t_s, on, off in ((t_red, 0, 1), (t_green, 1, 0)):
        images = cam.render_frame(scene, ego, NO_OBJECTS, t_s, cam.FRONT_CAMERAS)
        colours = (cam.LAMP_RED, cam.LAMP_GREEN)
        assert np.array_equal(_pixel(images["CAM_F0"], ego, lamp_ego[on]), colours[on])
        assert np.array_equal(_pixel(images["CAM_F0"], ego, lamp_ego[off]), cam.LAMP_OFF)
        st = _stitched(images)
        assert int(np.sum(np.abs(st - np.asarray(colours[on])).max(-1) < 60)) >= 3
        assert int(np.sum(np.abs(st - np.asarray(cam.WHITE)).max(-1) < 40)) > 20


def test_near_plane_clip_keeps_the_front_part():
    tri = np.array([[0.0, 0.0, -2.0], [1.0, 0.0, 4.0], [-1.0, 0.0, 4.0]])
    out = cam.clip_near(tri, 1.0)
    assert len(out) == 4 and np.all(out[:, 2] >= 1.0 - 1e-12)
    assert np.allclose(sorted(out[:, 2]), [1.0, 1.0, 4.0, 4.0])
    assert len(cam.clip_near(tri - [0, 0, 10], 1.0)) == 0
    assert np.array_equal(cam.clip_near(tri + [0, 0, 10], 1.0), tri + [0, 0, 10])


def test_near_plane_clip_of_a_soup_keeps_each_polygon_apart():
    """Three polygons in one CSR soup: wholly in front (kept bit for bit), wholly behind (gone), crossing
    (the front part, vertex order kept: a kept vertex, then the crossing point of its edge)."""
    front = np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 3.0], [0.0, 1.0, 2.5]])
    behind = front - [0, 0, 5]
    cross = np.array([[0.0, 0.0, -2.0], [1.0, 0.0, 4.0], [-1.0, 0.0, 4.0]])
    q = np.concatenate([front, behind, cross])
    out, off = cam.clip_near_soup(q, np.array([0, 3, 6, 9]), 1.0)
    assert off.tolist() == [0, 3, 3, 7]
    assert np.array_equal(out[:3], front)
    # edge 0 -> 1 crosses z = 1 at t = 0.5, vertex 1, vertex 2, edge 2 -> 0 crosses at t = 0.5
    assert np.allclose(out[3:], [[0.5, 0.0, 1.0], [1.0, 0.0, 4.0], [-1.0, 0.0, 4.0], [-0.5, 0.0, 1.0]])


def test_background_bands_tile_the_image_with_the_horizon_at_the_principal_point():
    runs = cam.background_runs(1920, 1080, 1.6)
    assert runs[0][0] == 0 and runs[-1][1] == 1080
    assert all(a[1] == b[0] and a[0] < a[1] for a, b in zip(runs[:-1], runs[1:]))
    assert len(runs) <= 2 * (cam.BACKGROUND_LEVELS + 1)
    colour = {v: c for v0, v1, c in runs for v in range(v0, v1)}
    cy = int(cam.INTRINSICS[1, 2])
    assert colour[cy - 1][2] > 200 and colour[cy - 1][2] > colour[cy - 1][0]  # sky (haze blue) above
    assert colour[1079] == cam.TERRAIN and colour[0][0] < colour[cy - 1][0]  # deeper blue towards the zenith
    img = np.asarray(cam._background(1920, 1080, 1.6))
    assert all(np.array_equal(img[v0:v1], np.broadcast_to(c, (v1 - v0, 1920, 3))) for v0, v1, c in runs)


def test_image_memory_reuse_restores_pillows_setting():
    before = Image.core.get_blocks_max()
    with cam.image_memory_reuse(before + 7):
        assert Image.core.get_blocks_max() == before + 7
        cam._background(64, 36, 1.6)
    assert Image.core.get_blocks_max() == before
