"""The synthetic world: written through the real writers, read back through the real readers."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import shapely
import yaml
from PIL import Image

from pipelines.core.errors import ConfigError
from pipelines.core.executors import ExecutorConfig
from pipelines.core.geometry import constant_velocity_poses, local_to_global
from pipelines.core.manifest import read_manifest
from pipelines.pdm.metrics import box_corners, polygons_from_corners
from pipelines.scenes.filters import resolve_split, scene_windows
from pipelines.scenes.logs import list_logs, read_log
from pipelines.scenes.maps import load_map
from pipelines.scenes.model import CAMERA_NAMES, KNOWN_NAMES
from pipelines.scenes.pcd import read_pcd
from pipelines.synth.behaviour import SITUATIONS, scene_situations, situation_shares
from pipelines.synth.camera import FRONT_CAMERAS
import pipelines.synth.expert as expert_mod
from pipelines.synth.expert import Ego, ExpertConfig
from pipelines.synth.mapwrite import drivable_union, network_layers
from pipelines.synth.navsplits import SCORES_NAME, keep_window
from pipelines.synth.roads import NetworkConfig, build_network
from pipelines.synth.stage import SynthConfig, generate_world, network_for, log_name
from pipelines.synth.traffic import (CORNER_TWIN_EXIT_M, CORNER_TWIN_LOOK_M, DIVERGE_CLEAR_M, EGO_FRONT_M,
                                     EGO_REAR_M, EGO_WIDTH_M, LANE_DROP_WAITING_MPS, LEFT_CONFLICT_M,
                                     LEFT_TURN_AFTER_S, Agent, IDMParams, LanePath, Occupancy, corner_twin_leader,
                                     corner_twins, crossing_lefts, lane_drop_leader, lane_drop_siblings,
                                     lane_leader, left_turn_clear_s, leader_envelope, left_turn_first, must_yield,
                                     place_on_walk, time_to_clear, time_to_cover, yield_clear_s)
from pipelines.synth.world import (CROSSWALK_LOOKBACK_M, PEDESTRIAN_GAP_MIN_M, PEDESTRIAN_GAP_S,
                                   SPAWN_STOP_DECEL_MPS2, WorldConfig, LIT_STOP_SETBACK_M, _spawn, _step_pedestrian,
                                   _step_vehicle, crosswalk_approaches, driving_commands, simulate_log, traffic_state)

SMALL_NET = NetworkConfig(grid_nodes_x=3, grid_nodes_y=3)
TINY = SynthConfig(logs=3, frames_per_log=16, maps=2, seed=3, network=SMALL_NET)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth") / "root"
    generate_world(TINY, root, ExecutorConfig(kind="serial"))
    return root


@pytest.fixture(scope="module")
def sims():
    """A few in-memory logs on one network (no I/O), with their 10 Hz traces."""
    net = network_for("us-nv-las-vegas-strip", 11, SMALL_NET)
    cfg = WorldConfig(frames_per_log=30, lidar=False, network=SMALL_NET)
    return net, cfg, [simulate_log(net, cfg, np.random.default_rng([11, i])) for i in range(12)]


def test_layout_and_splits(world):
    assert (world / "maps" / "nuplan-maps-v1.0.json").is_file()
    logs = list_logs(world / "navsim_logs" / "synth")
    assert [p.stem for p in logs] == sorted(log_name(i, 16) for i in range(3))
    assert logs[0].stem == "2026.01.01.00.00.00_synth-000_00000_00015"
    tts = world / "splits" / "train_test_split"
    body = yaml.safe_load((tts / "synth_train.yaml").read_text())
    assert body == {"defaults": [{"scene_filter": "synth_train"}], "data_split": "synth"}
    filt = yaml.safe_load((tts / "scene_filter" / "synth_train.yaml").read_text())
    assert filt["_target_"] == "navsim.common.dataclasses.SceneFilter" and filt["_convert_"] == "all"
    assert (filt["num_history_frames"], filt["num_future_frames"], filt["frame_interval"], filt["has_route"]) == (4, 10, 1, True)
    test = yaml.safe_load((tts / "scene_filter" / "synth_test.yaml").read_text())
    assert set(filt["log_names"]).isdisjoint(test["log_names"])
    assert len(filt["log_names"]) + len(test["log_names"]) == 3 and len(test["log_names"]) == 1
    split = resolve_split("synth_train", world)
    n = sum(len(scene_windows(read_log(p), split.scene_filter)) for p in list_logs(split.log_dir, split.scene_filter.log_names))
    assert n == 2 * (16 - 14 + 1)
    assert read_manifest(world, stage="synth").counts["logs"] == 3


def test_frames_have_every_key(world):
    log = read_log(list_logs(world / "navsim_logs" / "synth")[0])
    assert np.all(np.diff(log.timestamps_us) == 500_000)
    rendered = TINY.frames_per_log - 10  # camera_frames = "history": the last 10 frames are only future frames
    for i, f in enumerate(log.frames):
        assert len(f.token) == 16 and int(f.token, 16) >= 0
        assert set(f.cameras) == set(CAMERA_NAMES)
        assert all(c.data_path.endswith(".jpg") and c.intrinsics.shape == (3, 3) for c in f.cameras.values())
        assert f.driving_command.sum() == 1
        assert f.roadblock_ids == log.frames[0].roadblock_ids and len(f.roadblock_ids) >= 1
        assert set(f.annotations.names) <= set(KNOWN_NAMES)
        assert (world / "sensor_blobs" / "synth" / f.lidar_path).is_file()
        for name, c in f.cameras.items():  # default --cameras front: CAM_L0, CAM_F0, CAM_R0 are rendered
            assert (world / "sensor_blobs" / "synth" / c.data_path).is_file() == (name in FRONT_CAMERAS and i < rendered)
            assert c.data_path == f"{log.name}/{name}/{f.token}.jpg" and not c.distortion.any()
    with Image.open(world / "sensor_blobs" / "synth" / log.frames[0].cameras["CAM_F0"].data_path) as im:
        image = np.asarray(im)  # as NAVSIM reads camera images
    assert image.shape == (1080, 1920, 3) and image.dtype == np.uint8


def test_camera_frames_all_renders_every_frame_and_history_every_scenes_sensors(world, tmp_path):
    every = dataclasses.replace(TINY, logs=1, lidar=False, nav_splits=False, camera_frames="all")
    generate_world(every, tmp_path / "all", ExecutorConfig(kind="serial"))
    log = read_log(list_logs(tmp_path / "all" / "navsim_logs" / "synth")[0])
    assert all((tmp_path / "all" / "sensor_blobs" / "synth" / f.cameras[c].data_path).is_file()
               for f in log.frames for c in FRONT_CAMERAS)
    # the default ("history"): every scene window's history frames have their images
    split = resolve_split("synth_train", world)
    for p in list_logs(split.log_dir, split.scene_filter.log_names):
        lg = read_log(p)
        for w in scene_windows(lg, split.scene_filter):
            for f in lg.frames[w.start:w.start + w.num_history_frames]:
                assert (world / "sensor_blobs" / "synth" / f.cameras["CAM_F0"].data_path).is_file()
    with pytest.raises(ConfigError, match="camera_frames"):
        dataclasses.replace(TINY, camera_frames="future")


def test_determinism_independent_of_workers(world, tmp_path):
    other = tmp_path / "again"
    generate_world(TINY, other, ExecutorConfig(kind="process", workers=2))
    for sub in ("navsim_logs", "sensor_blobs", "splits"):
        a = sorted(p.relative_to(world) for p in (world / sub).rglob("*") if p.is_file())
        b = sorted(p.relative_to(other) for p in (other / sub).rglob("*") if p.is_file())
        assert a == b
        for rel in a:
            assert (world / rel).read_bytes() == (other / rel).read_bytes(), rel
    la = network_layers(build_network("us-ma-boston", SMALL_NET, np.random.default_rng(5)))
    lb = network_layers(build_network("us-ma-boston", SMALL_NET, np.random.default_rng(5)))
    for name in la:
        assert np.array_equal(la[name].fids, lb[name].fids)
        assert all(shapely.equals_exact(g, h, 0.0) for g, h in zip(la[name].geometries, lb[name].geometries))


class _StopAfterLogs:
    """A progress reporter that interrupts the run (as Ctrl-C would) after `n` logs."""

    def __init__(self, n: int):
        self.n, self.phase = n, ""

    def start(self, total, description, unit=None):
        self.phase, self.done = description, 0

    def advance(self, n=1):
        self.done += n
        if self.phase == "logs" and self.done >= self.n:
            raise KeyboardInterrupt

    def stop(self):
        pass


def test_an_interrupted_world_resumes_to_the_same_bytes(world, tmp_path):
    root = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        generate_world(TINY, root, ExecutorConfig(kind="serial"), _StopAfterLogs(1))
    assert not (root / "manifest.json").exists() and len(list_logs(root / "navsim_logs" / "synth")) == 1
    with pytest.raises(ConfigError, match="unfinished, made with another config"):  # another config does not resume
        generate_world(dataclasses.replace(TINY, seed=4), root, ExecutorConfig(kind="serial"))
    summary = generate_world(TINY, root, ExecutorConfig(kind="serial"))
    assert summary["resumed_logs"] == 1 and summary["counts"]["logs"] == 3
    assert not (root / ".synth_progress").exists()
    for sub in ("navsim_logs", "sensor_blobs", "splits"):
        files = sorted(p.relative_to(world) for p in (world / sub).rglob("*") if p.is_file())
        assert files == sorted(p.relative_to(root) for p in (root / sub).rglob("*") if p.is_file())
        assert all((world / rel).read_bytes() == (root / rel).read_bytes() for rel in files)
    assert read_manifest(root, stage="synth").counts == read_manifest(world, stage="synth").counts


def test_map_loads_with_consistent_lane_graph(world):
    for loc in ("us-nv-las-vegas-strip", "us-ma-boston"):
        m = load_map(world / "maps", loc)
        net = network_for(loc, TINY.seed, SMALL_NET)
        conns = [ln for ln in net.lanes.values() if ln.kind == "connector"]
        assert conns
        for c in conns:
            lc = m.lane_connector(c.fid)
            (src,), (dst,) = lc.incoming_ids, lc.outgoing_ids
            a, b = m.lane(src), m.lane(dst)
            assert np.hypot(*(lc.discrete_path[0, :2] - a.discrete_path[-1, :2])) < 0.05
            assert np.hypot(*(lc.discrete_path[-1, :2] - b.discrete_path[0, :2])) < 0.05
            assert str(c.fid) in a.outgoing_ids and str(c.fid) in b.incoming_ids
            assert lc.has_traffic_light == c.lit
        inter = shapely.union_all([i.polygon for i in net.intersections.values()])
        uncovered = shapely.difference(shapely.union_all([c.polygon() for c in conns]), inter).area
        assert uncovered < 1.0
        for rb in net.roadblocks.values():
            if rb.kind == "roadblock":
                lanes = m.roadblock(rb.fid)
                assert [int(x) for x in lanes.interior_ids] == sorted(rb.lane_fids)


def test_expert_is_kinematically_plausible(sims):
    net, cfg, results = sims
    drivable = drivable_union(net).buffer(0.3)
    shapely.prepare(drivable)
    for sim in results:
        e = sim.ego  # (T, 6) x, y, yaw, v, a, yaw_rate at 10 Hz
        v, a, yr = e[:, 3], e[:, 4], e[:, 5]
        assert v.min() >= 0.0
        assert -4.05 <= a.min() and a.max() <= 2.4
        assert np.abs(np.diff(a) / 0.1).max() <= 5.0 + 1e-6
        assert np.abs(yr).max() <= 0.95
        step = np.diff(e[:, :2], axis=0)
        moving = np.hypot(*step.T) > 0.3
        motion = np.arctan2(step[:, 1], step[:, 0])
        dh = np.angle(np.exp(1j * (motion - e[:-1, 2])))
        assert np.abs(dh[moving]).max() < 0.15
        corners = np.array([[EGO_FRONT_M, 0.5 * EGO_WIDTH_M, 0], [EGO_FRONT_M, -0.5 * EGO_WIDTH_M, 0],
                            [-EGO_REAR_M, 0.5 * EGO_WIDTH_M, 0], [-EGO_REAR_M, -0.5 * EGO_WIDTH_M, 0]])
        for pose in e[::5, :3]:
            pts = local_to_global(corners, pose)[:, :2]
            assert shapely.contains_xy(drivable, pts[:, 0], pts[:, 1]).all(), pose


def _ego_polygon(pose: np.ndarray) -> shapely.Polygon:
    corners = np.array([[EGO_FRONT_M, 0.5 * EGO_WIDTH_M, 0], [EGO_FRONT_M, -0.5 * EGO_WIDTH_M, 0],
                        [-EGO_REAR_M, -0.5 * EGO_WIDTH_M, 0], [-EGO_REAR_M, 0.5 * EGO_WIDTH_M, 0]])
    return shapely.Polygon(local_to_global(corners, pose)[:, :2])


@pytest.fixture(scope="module")
def city_sims():
    """24 logs of 40 frames on two full-size cities (no I/O)."""
    cfg = WorldConfig(frames_per_log=40, lidar=False)
    nets = [network_for(c, 3, NetworkConfig()) for c in ("us-nv-las-vegas-strip", "us-ma-boston")]
    return nets, cfg, [(nets[i % 2], simulate_log(nets[i % 2], cfg, np.random.default_rng([3, i]))) for i in range(24)]


def test_red_lights_obeyed(city_sims):
    """NAVSIM's TLC: at no 10 Hz step does the ego polygon intersect the whole polygon of a red lane
    connector of its route (here: any red connector leaving a lane the ego drove on), and the ego never
    enters a lit connector on red."""
    _, cfg, results = city_sims
    conn_poly = {}
    checked = entered = 0
    for net, sim in results:
        lanes = sim.ego_lane
        route = {net.lanes[int(f)].group_fid for f in lanes}
        driven = {int(f) for f in lanes}
        cands = [c for f in driven if net.lanes[f].kind == "lane" for c in net.lanes[f].successors
                 if net.lanes[c].lit and net.lanes[c].group_fid in route]
        for i in range(len(lanes)):
            t = (cfg.warmup_s / cfg.sim_dt_s + i) * cfg.sim_dt_s
            ego = _ego_polygon(sim.ego[i, :3])
            for c in cands:
                if not net.light_state(c, t)[0]:
                    continue
                poly = conn_poly.setdefault((net.location, c), net.lanes[c].polygon())
                if poly.distance(ego) < 30.0:
                    checked += 1
                assert not poly.intersects(ego), (c, t)
            ln = net.lanes[int(lanes[i])]
            if i and lanes[i] != lanes[i - 1] and ln.kind == "connector" and ln.lit:
                entered += 1
                assert not net.light_state(ln.fid, t)[0], (ln.fid, t)
    assert checked > 0 and entered > 0


def test_right_turns_keep_to_the_kerb(city_sims):
    """Mid-way through a right turn the expert's rear axle sits towards the kerb (about
    `right_turn_inset_m`) and its lateral acceleration stays near `right_turn_lateral_accel_mps2`."""
    _, cfg, results = city_sims
    offsets, lat_acc = [], []
    for net, sim in results:
        for i, f in enumerate(sim.ego_lane):
            ln = net.lanes[int(f)]
            if ln.kind != "connector" or ln.turn != "right":
                continue
            p = sim.ego[i, :2]
            j = int(np.argmin(np.hypot(*(ln.xy - p).T)))
            if not 0.4 < ln.s[j] / ln.length < 0.6:
                continue
            h = ln.heading[j]
            offsets.append(-(p[0] - ln.xy[j, 0]) * np.sin(h) + (p[1] - ln.xy[j, 1]) * np.cos(h))
            lat_acc.append(abs(sim.ego[i, 3] * sim.ego[i, 5]))
    assert len(offsets) > 20
    inset, a_lat = cfg.expert.right_turn_inset_m, cfg.expert.right_turn_lateral_accel_mps2
    assert -inset - 0.3 < np.median(offsets) < -0.5 * inset, np.median(offsets)
    assert np.max(lat_acc) < a_lat + 0.5, np.max(lat_acc)


def test_no_parking_near_junctions():
    """No parked-car slot lies within `parking_clear_m` of a road's end (the junction mouth lies
    `junction_mouth_m` into the road), and the rule only removes slots: the rest of the map is unchanged."""
    cfg = NetworkConfig()
    free = dataclasses.replace(cfg, parking_clear_m=8.0)  # slots are drawn from 8 m anyway: no rule
    for seed in (0, 1):
        net, ref = network_for("us-ma-boston", seed, cfg), network_for("us-ma-boston", seed, free)
        polys = shapely.union_all([i.polygon for i in net.intersections.values()])
        d = shapely.distance(polys, shapely.points(net.parking_slots[:, :2]))
        assert len(d) > 50 and d.min() > cfg.parking_clear_m - cfg.junction_mouth_m - 1.0, d.min()
        assert shapely.distance(polys, shapely.points(ref.parking_slots[:, :2])).min() < d.min()
        kept = {tuple(np.round(p, 6)) for p in net.parking_slots}
        assert kept < {tuple(np.round(p, 6)) for p in ref.parking_slots}
        assert sorted(net.lanes) == sorted(ref.lanes) and sorted(net.carparks) == sorted(ref.carparks)
        assert all(np.array_equal(net.lanes[f].xy, ref.lanes[f].xy) for f in net.lanes)


def test_a_painted_median_parts_the_two_directions_and_stays_drivable():
    """The two directions' innermost lanes lie their half widths plus `median_width_m` apart (centre to
    centre, along the whole road), the median between them is drivable and each innermost lane's polygon
    covers its half, up to the road's centre line (as nuPlan's lanes tile their road; NAVSIM counts the ego's
    centre in no route lane as in oncoming traffic), its left boundary on that line; with 0 the lanes touch."""
    for median in (NetworkConfig().median_width_m, 0.0):
        cfg = dataclasses.replace(NetworkConfig(), median_width_m=median)
        assert cfg.median_width_m == median and NetworkConfig().median_width_m == 1.2
        net = network_for("us-ma-boston", 0, cfg)
        drivable = drivable_union(net)
        pairs = [(ln, net.lanes[ln.oncoming_fid]) for ln in net.lanes.values()
                 if ln.kind == "lane" and ln.oncoming_fid is not None and ln.fid < ln.oncoming_fid]
        assert len(pairs) > 10
        for a, b in pairs:
            mid = a.xy[len(a.xy) // 2]
            d = np.hypot(*(b.xy - mid).T)
            assert abs(d.min() - (0.5 * (a.width_m + b.width_m) + median)) < 0.02, (d.min(), median)
            centre = 0.5 * (mid + b.xy[int(np.argmin(d))])  # the road's centre line, between the two
            assert drivable.contains(shapely.Point(centre))
            for ln, other in ((a, b), (b, a)):
                own = ln.polygon()
                assert own.distance(shapely.Point(centre)) < 0.02 and own.intersection(other.polygon()).area < 0.05
                near = ln.xy[int(np.argmin(np.hypot(*(ln.xy - centre).T)))]
                inside = centre + 0.1 * (near - centre) / np.hypot(*(near - centre))  # 0.1 m to ln's side
                assert own.contains(shapely.Point(inside)) and not other.polygon().contains(shapely.Point(inside))
                left = net.boundaries[ln.left_boundary_fid]
                assert left.distance(shapely.Point(centre)) < 0.02


def test_world_statistics(city_sims):
    """Realistic signals: the ego is stopped in roughly 10-20 % of frames; bicycles ride in most logs;
    the expert passes obstacles in several logs, within its lane or through the oncoming lane."""
    _, cfg, results = city_sims
    stopped, bikes, passes, overtakes = [], 0, 0, 0
    for net, sim in results:
        stopped.append(np.mean(sim.ego[sim.frame_steps, 3] < 0.5))
        names = np.concatenate([o["name"] for o in sim.frames_objects])
        bikes += int((names == "bicycle").any())
        passes += int("overtake" in sim.maneuvers or "nudge" in sim.maneuvers)
        overtakes += int("overtake" in sim.maneuvers)
    assert 0.05 < np.mean(stopped) < 0.25, np.mean(stopped)
    assert bikes >= 12 and passes >= 3 and overtakes >= 1, (bikes, passes, overtakes)


def test_two_phase_signals():
    """Opposing approaches share a phase; every approach sees amber (not red) before red, and reds last
    10-25 s in cycles of 25-50 s."""
    net = network_for("us-ma-boston", 0, NetworkConfig())
    lit = [i for i in net.intersections.values() if i.lit]
    assert lit
    for inter in lit:
        assert inter.n_phases == 2 and 25.0 <= net.cycle_of(inter) <= 50.0
        for c in inter.connector_fids[:6]:
            ts = np.arange(0.0, net.cycle_of(inter), 0.1)
            red = np.array([net.light_state(c, t)[0] for t in ts])
            assert 10.0 <= red.sum() * 0.1 <= 25.0
        lefts = [net.lanes[c] for c in inter.connector_fids if net.lanes[c].turn == "left" and net.lanes[c].yield_to]
        for ln in lefts:  # permissive left: yields to the oncoming approach, which is green at the same time
            opp = [f for f in ln.yield_to if net.lanes[f].kind == "connector"]
            assert all(net.lanes[f].phase == ln.phase for f in opp)


def test_driving_commands_cover_turns(sims):
    net, cfg, results = sims
    total = np.sum([driving_commands(s, cfg).sum(axis=0) for s in results], axis=0)
    assert total[0] > 0 and total[1] > 0 and total[2] > 0


@pytest.mark.parametrize("log_index", [0, 1, 2])
def test_tracks_are_stable(world, log_index):
    """Tracks keep their tokens and move as their velocities say between every pair of frames (every
    0.5 s frame lands on a different phase of the traffic sub-step, so a lag error shows here)."""
    log = read_log(list_logs(world / "navsim_logs" / "synth")[log_index])
    seen: dict[str, list[tuple[int, np.ndarray, np.ndarray]]] = {}
    for k, f in enumerate(log.frames):
        a = f.annotations
        assert len(set(a.track_tokens)) == len(a)
        glob = local_to_global(a.boxes[:, [0, 1, 6]], f.ego_pose)
        c, s = np.cos(f.ego_yaw), np.sin(f.ego_yaw)
        vel = np.stack([c * a.velocity_3d[:, 0] - s * a.velocity_3d[:, 1],
                        s * a.velocity_3d[:, 0] + c * a.velocity_3d[:, 1]], 1)
        for tok, g, v in zip(a.track_tokens, glob, vel):
            seen.setdefault(tok, []).append((k, g, v))
    multi = [t for t in seen.values() if len(t) > 3]
    assert multi
    for track in multi:
        for (k0, g0, v0), (k1, g1, v1) in zip(track, track[1:]):
            if k1 == k0 + 1:  # moved about as its velocity says
                assert np.hypot(*(g1[:2] - g0[:2] - 0.25 * (v0 + v1))) < 1.0


def test_point_clouds_hit_boxes(world):
    log = read_log(list_logs(world / "navsim_logs" / "synth")[0])
    hits = 0
    for f in log.frames[:6]:
        pts = read_pcd(world / "sensor_blobs" / "synth" / f.lidar_path)
        assert pts.dtype == np.float32 and pts.shape[0] == 6 and 3000 < pts.shape[1] < 25000
        assert np.all(np.isfinite(pts)) and pts[2].min() > -0.2
        for b in f.annotations.boxes:
            if np.hypot(b[0], b[1]) > 30:
                continue
            c, s = np.cos(b[6]), np.sin(b[6])
            dx, dy = pts[0] - b[0], pts[1] - b[1]
            lx, ly = c * dx + s * dy, -s * dx + c * dy
            inside = (np.abs(lx) < b[3] / 2 + 0.1) & (np.abs(ly) < b[4] / 2 + 0.1) & (pts[2] > 0.2) & (pts[2] < b[2] + b[5] / 2 + 0.1)
            hits += int(inside.any())
    assert hits > 0


def test_nav_splits_follow_navsims_rule(world):
    """synth_navtrain / synth_navtest hold exactly the windows of synth_train / synth_test where the
    constant-velocity agent scores PDMS < 0.8 and the expert PDMS >= 0.8 (v1), as NAVSIM selected its splits."""
    scores = pq.read_table(world / "splits" / SCORES_NAME).to_pylist()
    assert len(scores) == 3 * (16 - 14 + 1)
    for r in scores:
        assert r["kept"] == (r["cv_pdms"] < 0.8 and r["human_pdms"] >= 0.8)
    for nav, base in (("synth_navtrain", "synth_train"), ("synth_navtest", "synth_test")):
        split, all_windows = resolve_split(nav, world), resolve_split(base, world)
        kept = {r["token"] for r in scores if r["kept"] and r["log_name"] in all_windows.scene_filter.log_names}
        tokens = {w.token for p in list_logs(split.log_dir, split.scene_filter.log_names)
                  for w in scene_windows(read_log(p), split.scene_filter)}
        assert tokens == kept and split.scene_filter.frame_interval == 1
    counts = read_manifest(world, stage="synth").counts
    assert counts["synth_navtrain_scenes"] + counts["synth_navtest_scenes"] == sum(r["kept"] for r in scores)


def test_nav_split_scores_are_v1_pdms_of_constant_velocity_and_the_log(world):
    """Every recorded window score is recomputed from the public scorer: a fresh v1 metric cache per scene
    (NAVSIM v1.1) and, each scored alone, NAVSIM's ConstantVelocityAgent (the current speed |v| along the
    current heading, 8 poses at 0.5 s) and the logged future; a change of agent, version or cache shows."""
    from pipelines.core.errors import CddriveError
    from pipelines.pdm.cache import MetricCacheConfig, build_context
    from pipelines.pdm.config import get_config
    from pipelines.pdm.scorer import score_trajectories
    from pipelines.synth.navsplits import WINDOWS

    recorded = {r["token"]: r for r in pq.read_table(world / "splits" / SCORES_NAME).to_pylist()}
    log = read_log(list_logs(world / "navsim_logs" / "synth")[0])
    nmap = load_map(world / "maps", log.map_location)
    checked = 0
    for w in scene_windows(log, WINDOWS):
        r = recorded[w.token]
        try:
            ctx = build_context(w, nmap, MetricCacheConfig(version="v1"))
        except CddriveError:
            assert np.isnan(r["cv_pdms"]) and np.isnan(r["human_pdms"]) and not r["kept"]
            continue
        vx, vy = np.asarray(w.current_frame.ego_dynamic_state)[:2]
        cv = np.zeros((1, 8, 3))
        cv[0, :, 0] = 0.5 * np.arange(1, 9) * np.hypot(vx, vy)
        (cv_pdms,) = score_trajectories(ctx, cv, 0.5, get_config("v1")).score
        (human_pdms,) = score_trajectories(ctx, w.future_trajectory(8)[None], 0.5, get_config("v1")).score
        assert np.isclose(r["cv_pdms"], cv_pdms, rtol=0, atol=1e-12)
        assert np.isclose(r["human_pdms"], human_pdms, rtol=0, atol=1e-12)
        assert r["kept"] == bool(cv_pdms < 0.8 and human_pdms >= 0.8)
        checked += 1
    assert checked > 0


def test_nav_rule_boundaries():
    assert keep_window(0.7999, 0.8) and keep_window(0.0, 1.0)
    assert not keep_window(0.8, 1.0) and not keep_window(0.5, 0.7999)
    assert not keep_window(float("nan"), 1.0) and not keep_window(0.5, float("nan"))


def test_constant_velocity_agent_poses():
    poses = constant_velocity_poses(np.array([[3.0, 4.0]]))[0]
    assert poses.shape == (8, 3) and np.allclose(poses[:, 0], 2.5 * np.arange(1, 9)) and not poses[:, 1:].any()


def test_behaviour_mix_covers_every_situation(city_sims):
    """Over 24 logs the expert changes lanes, passes obstacles, turns both ways and goes straight at
    junctions, follows and stops behind vehicles, waits at red lights, yields to vehicles, slows for people
    and sets off from stops; every scene carries a label, "cruise" only alone."""
    nets, cfg, results = city_sims
    per_scene = []
    for net, sim in results:
        turns = [net.lanes[int(f)].turn if net.lanes[int(f)].kind == "connector" else "" for f in sim.ego_lane]
        scenes = scene_situations(sim.ego, turns, sim.maneuvers, sim.reasons, sim.frame_steps)
        assert [f for f, _ in scenes] == list(range(3, cfg.frames_per_log - 10))
        per_scene += [labels for _, labels in scenes]
    shares = situation_shares(per_scene)
    assert set(shares) == set(SITUATIONS) and all(0.0 <= v <= 1.0 for v in shares.values())
    # waiting (< 2 m/s) for people is rare (0-4 % of scenes, depending on the world's seed): in these 24
    # logs the expert only slows for them, so here it is their limiting its speed that must occur
    assert all(shares[s] > 0 for s in SITUATIONS if s != "yield_pedestrian"), shares
    assert any(w == "crosswalk" or w.startswith("lead_pedestrian") for _, sim in results for w in sim.reasons)
    assert all(labels == {"cruise"} or "cruise" not in labels for labels in per_scene)


def test_pedestrians_step_out_only_into_long_gaps():
    """People at a crosswalk's kerb wait while a vehicle would reach the crosswalk within
    PEDESTRIAN_GAP_S (at least PEDESTRIAN_GAP_MIN_M), also when it is still on a lane before the crossed one."""
    net = network_for("us-ma-boston", 0, NetworkConfig())
    cw = next(c for c in net.crosswalks.values())
    approaches = crosswalk_approaches(net, cw.fid)
    for f in cw.lane_fids:  # the crossed lanes, at the crosswalk's near edge
        c0 = next(c[0] for c in net.lanes[f].crosswalks if c[2] == cw.fid)
        assert (f, c0) in approaches
    before = [(fid, base) for fid, base in approaches if fid not in cw.lane_fids]
    assert before and all(base - net.lanes[fid].length < CROSSWALK_LOOKBACK_M for fid, base in before)
    f = cw.lane_fids[0]

    def steps_out(v: float, d: float) -> bool:
        """Does a waiting pedestrian start with one vehicle d m short of the crosswalk at v m/s on f's side?"""
        fid, base = next((fid, base) for fid, base in approaches if 0.0 <= base - d <= net.lanes[fid].length
                         and (fid == f or fid in _upstream(net, f)))
        occ = Occupancy()
        occ.add(fid, base - d, v, 4.6, 7)
        ped = Agent(1, "pedestrian", np.array([0.7, 0.7, 1.7]), walk=np.stack([cw.a, cw.b]),
                    walk_len=float(np.linalg.norm(cw.b - cw.a)), start_t=0.0, crosswalk=cw.fid, v0=1.3, active=False)
        place_on_walk(ped)
        _step_pedestrian(net, ped, 0.0, 0.2, occ)
        return ped.active

    gap_12 = PEDESTRIAN_GAP_S * 12.0
    assert not steps_out(12.0, gap_12 - 2.0) and steps_out(12.0, gap_12 + 2.0)
    assert not steps_out(2.0, PEDESTRIAN_GAP_MIN_M - 2.0) and steps_out(2.0, PEDESTRIAN_GAP_MIN_M + 2.0)
    assert steps_out(12.0, -3.0)  # a vehicle past the crosswalk does not hold anyone back


def _upstream(net, fid: int, depth: int = 3) -> set[int]:
    """Lanes up to `depth` predecessors back from lane `fid`."""
    out, todo = set(), [fid]
    for _ in range(depth):
        todo = [p for t in todo for p in net.lanes[t].predecessors if p not in out]
        out.update(todo)
    return out


def test_a_started_left_turn_goes_first():
    """A permissive left turner that has started (on its connector, or committed on the lane before it)
    holds back the straight traffic it crosses until it is clear of the conflict; one waiting at its line
    or past the conflict does not."""
    net = network_for("us-ma-boston", 0, NetworkConfig())
    straight = next(ln for ln in net.lanes.values() if ln.kind == "connector" and ln.lit and ln.turn == "straight"
                    and crossing_lefts(net, ln.fid))
    (lf, s_end), = crossing_lefts(net, straight.fid)
    left = net.lanes[lf]
    assert left.turn == "left" and straight.fid in left.yield_to and 0.0 < s_end <= left.length
    gaps = np.linalg.norm(left.xy[:, None] - straight.xy[None], axis=-1).min(axis=1)
    assert gaps.min() < 1.0 and gaps[left.s > s_end].min() >= LEFT_CONFLICT_M  # they cross; past s_end, clear
    occ = Occupancy()
    assert left_turn_clear_s(net, straight.fid, occ, -1) == 0.0
    occ.add(lf, 2.0, 5.0, 4.6, 7)  # on the connector, its rear 0.3 m into it
    assert left_turn_clear_s(net, straight.fid, occ, -1) == pytest.approx((s_end - 2.0 + 2.3) / 5.0)
    assert left_turn_clear_s(net, straight.fid, occ, 7) == 0.0  # its own occupancy
    past = Occupancy()
    past.add(lf, s_end + 2.4, 5.0, 4.6, 7)
    assert left_turn_clear_s(net, straight.fid, past, -1) == 0.0
    pred = left.predecessors[0]
    waiting = Occupancy()
    waiting.add(pred, net.lanes[pred].length - 3.0, 0.0, 4.6, 8)
    waiting.next_fid[8] = lf  # bound for the left turn
    assert left_turn_clear_s(net, straight.fid, waiting, -1) == 0.0  # at its line, not committed: yields
    waiting.left_committed.add(8)
    assert left_turn_clear_s(net, straight.fid, waiting, -1) == pytest.approx((3.0 + s_end + 2.3) / 2.0)

    t_left = left_turn_clear_s(net, straight.fid, occ, -1)
    assert left_turn_first(net, straight.fid, occ, 9, 10.0, 10.0 * (t_left + LEFT_TURN_AFTER_S) - 1.0)
    assert not left_turn_first(net, straight.fid, occ, 9, 10.0, 10.0 * (t_left + LEFT_TURN_AFTER_S) + 1.0)
    assert not left_turn_first(net, straight.fid, past, 9, 10.0, 0.0)


def test_the_expert_waits_for_people_who_reach_its_part_of_a_crosswalk_before_it_has_crossed():
    """Someone walking towards the ego's part of a crosswalk stops it if they get there before the ego, at
    its speed, has crossed (looking `crosswalk_look_s` ahead: at least 2.5 s, at most 6 s), not if they get
    there later."""
    net = network_for("us-ma-boston", 0, NetworkConfig())
    cfg = ExpertConfig()
    lane = next(ln for ln in net.lanes.values() if ln.kind == "lane" and ln.crosswalks and ln.crosswalks[0][0] > 60.0)
    c0, c1, cw_fid = lane.crosswalks[0]
    cw = net.crosswalks[cw_fid]
    axis = (cw.b - cw.a) / np.linalg.norm(cw.b - cw.a)
    u_lane = float((lane.xy[int(np.searchsorted(lane.s, c0))] - cw.a) @ axis)
    edge = 0.5 * lane.width_m + 1.0  # crosswalk_blocked's part of the crossing: the lane's width plus 1 m

    def stop_for(gap_m: float, v: float, reach_s: float) -> str:
        """Why the ego, gap_m short of its stop point at v, stops for a person reaching its part in reach_s."""
        ego = Ego(net, lane.fid, 0.0, v, cfg, np.random.default_rng(0))
        ego.path = LanePath(net, [lane.fid]).arrays()
        ego.s = c0 - cfg.stop_margin_m - gap_m - EGO_FRONT_M
        people = {cw_fid: [(u_lane - edge - 1.4 * reach_s, 1.4)]}
        return ego._stop_gap(0.0, 0, {}, people, Occupancy())[1]

    # at 8 m/s from 30 m the ego crosses in (30 + 1 + width + length) / 8 s: about 5 s
    crossed = (30.0 + cfg.stop_margin_m + (c1 - c0) + EGO_FRONT_M + EGO_REAR_M) / 8.0
    assert 4.0 < crossed < 6.0
    assert stop_for(30.0, 8.0, crossed - 0.5) == "crosswalk"
    assert stop_for(30.0, 8.0, crossed + 0.5) == ""
    assert stop_for(30.0, 8.0, 2.0) == "crosswalk"  # within the shortest look, whatever the speed
    # slow and far: the look is capped at 6 s
    assert stop_for(20.0, 2.0, cfg.crosswalk_look_s[1] - 0.3) == "crosswalk"
    assert stop_for(20.0, 2.0, cfg.crosswalk_look_s[1] + 0.3) == ""


def test_a_junction_is_committed_to_only_near_its_line():
    """A car that will turn left (or go straight) on green with no conflicting traffic keeps checking until
    it can no longer stop comfortably short of the line, so a car that appears meanwhile is still yielded
    to: a started left turn from the other side stops a straight car that had decided to go."""
    net = network_for("us-ma-boston", 0, NetworkConfig())
    left, straight = next((ln, net.lanes[c]) for ln in net.lanes.values()
                          if ln.kind == "connector" and ln.lit and ln.turn == "left"
                          for c in net.lanes[ln.predecessors[0]].successors if net.lanes[c].turn == "straight")
    pred = net.lanes[left.predecessors[0]]
    t = next(t for t in np.arange(0.0, 200.0, 0.5) if net.light_state(left.fid, t)[1] > 12.0)  # green a while

    def committed(conn, to_line_m: float) -> bool:
        car = Agent(3, "vehicle", np.array([4.6, 1.9, 1.6]), path=LanePath(net, [pred.fid, conn.fid]), v0=10.0)
        car.v = 10.0
        car.s = pred.length - LIT_STOP_SETBACK_M - to_line_m - 2.3  # front to_line_m short of the stop line
        _step_vehicle(net, car, t, 0.1, Occupancy(), {}, {}, IDMParams(), IDMParams(time_gap_s=0.8, min_gap_m=0.5))
        return conn.fid in car.committed

    reach = 2.0 + 10.0 ** 2 / 6.0  # the car's comfortable stop from 10 m/s, plus 2 m
    assert not committed(left, reach + 5.0) and committed(left, reach - 2.0)
    assert not committed(straight, reach + 5.0) and committed(straight, reach - 2.0)

    crossed = next(ln for ln in net.lanes.values() if ln.kind == "connector" and ln.lit and ln.turn == "straight"
                   and crossing_lefts(net, ln.fid))
    (lf, _), = crossing_lefts(net, crossed.fid)
    t = next(t for t in np.arange(0.0, 200.0, 0.5) if net.light_state(crossed.fid, t)[1] > 12.0)
    pred = net.lanes[crossed.predecessors[0]]

    def braking(occ: Occupancy) -> float:
        car = Agent(3, "vehicle", np.array([4.6, 1.9, 1.6]), path=LanePath(net, [pred.fid, crossed.fid]), v0=10.0)
        car.v, car.s = 10.0, pred.length - LIT_STOP_SETBACK_M - (reach + 15.0) - 2.3
        _step_vehicle(net, car, t, 0.1, occ, {}, {}, IDMParams(), IDMParams(time_gap_s=0.8, min_gap_m=0.5))
        assert crossed.fid not in car.committed
        return -car.a

    started = Occupancy()
    started.add(lf, 3.0, 5.0, 4.6, 7)  # a left turner on its connector, across the straight car's path
    assert braking(Occupancy()) < 0.5 and braking(started) > 1.0


def test_one_pass_goes_by_the_obstacles_the_return_would_head_at():
    """Passing a blocking cone, the expert also goes by a car parked a little into its lane 20 m after it
    (heading back in at it fails NAVSIM's TTC), but not by one at the kerb or by things across the road;
    the shortest pass ends at the cone."""
    net = network_for("us-ma-boston", 0, NetworkConfig())
    lane = next(ln for ln in net.lanes.values() if ln.kind == "lane" and ln.oncoming_fid is not None
                and ln.length > 120.0 and np.abs(ln.curvature).max() < 1e-3)
    ego = Ego(net, lane.fid, 10.0, 8.0, ExpertConfig(), np.random.default_rng(0))

    def at(s: float, d: float) -> list[float]:
        x, y, h = ego.path.pose_at(s)
        return [x - d * math.sin(h), y + d * math.cos(h), h]

    cone, car_in, car_kerb, across = at(40.0, 0.0), at(65.0, -1.3), at(90.0, -2.9), at(55.0, 3.5)
    sizes = [[0.4, 0.4, 0.7], [4.6, 1.9, 1.6], [4.6, 1.9, 1.6], [4.6, 1.9, 1.6]]
    objs = {"xy": np.array([p[:2] for p in (cone, car_in, car_kerb, across)]),
            "yaw": np.array([p[2] for p in (cone, car_in, car_kerb, across)]),
            "size": np.array(sizes), "static": np.ones(4, bool)}
    ramp = 32.0
    (end, left), (end0, left0) = ego._pass_extent(lane, 0, 39.8, ramp, objs)
    assert end == pytest.approx(65.0 + 2.3, abs=0.05) and left == pytest.approx(0.2, abs=0.01)
    assert end0 == pytest.approx(39.8 + 0.4) and left0 == pytest.approx(0.2, abs=0.01)
    # beyond the return's reach (the cone's far end + 9 m + the ramp), a car in the lane is a new pass
    objs["xy"][1] = at(40.2 + 9.0 + ramp + 4.0, -1.3)[:2]
    assert ego._pass_extent(lane, 0, 39.8, ramp, objs)[0][0] == pytest.approx(39.8 + 0.4, abs=0.05)


def test_stop_distance_follows_the_braking_law():
    """Ego._stop_distance: braking at max_decel_mps2 from the start is v^2 / 2D plus the soft stop's tail
    (under 2 m); starting from accelerating, the firm-jerk ramp to -D comes first (distance v t + a t^2 / 2
    - j t^3 / 6 over t = (a + D) / j, then the rest from the speed it leaves)."""
    net = network_for("us-ma-boston", 0, NetworkConfig())
    lane = next(ln for ln in net.lanes.values() if ln.kind == "lane")
    ego = Ego(net, lane.fid, 1.0, 10.0, ExpertConfig(), np.random.default_rng(0))
    cfg = ego.cfg
    big_d, j = cfg.max_decel_mps2, cfg.firm_jerk_mps3

    def dist(v: float, a: float) -> float:
        ego.v, ego.a = v, a
        return ego._stop_distance()

    assert 100.0 / (2 * big_d) <= dist(10.0, -big_d) < 100.0 / (2 * big_d) + 2.0
    t = (1.8 + big_d) / j
    v1 = 10.0 + 1.8 * t - 0.5 * j * t * t
    # (in 0.1 s steps that change the acceleration before they integrate, as `step` does: within v dt)
    assert dist(10.0, 1.8) == pytest.approx(10.0 * t + 0.9 * t * t - j * t ** 3 / 6 + dist(v1, -big_d), abs=1.0)
    assert dist(0.0, 0.0) == 0.0 and dist(5.0, 0.0) < dist(8.0, 0.0) < dist(8.0, 1.0)


def test_time_to_clear_follows_the_fastest_profile_under_the_caps():
    """traffic.time_to_clear: with one cap it is the closed form (accelerate at a to the cap, then hold);
    a slow section ahead (a turn's curve speed) slows only the metres braked into it and itself -- the
    approach keeps its speed (the old estimate covered the whole distance at the curve speed, and the ego
    stood at green lights it had 12 s to clear); raising a cap never makes it slower."""
    x = np.linspace(0.0, 50.0, 101)
    for v0 in (0.0, 5.0, 12.0):
        assert time_to_clear(x, np.full(101, 10.0), v0, 1.8, 2.0) == pytest.approx(
            time_to_cover(50.0, v0, 1.8, 10.0), rel=2e-3)
    cap = np.where(x < 30.0, 13.0, 4.0)
    # by hand, from 10 m/s: accelerate until sqrt(100 + 3.6 x) meets the braking envelope sqrt(16 + 4 (30 - x))
    # at x = 36 / 7.6, brake at 2 m/s^2 to 4 m/s at x = 30, then 20 m at 4 m/s
    xm = 36.0 / 7.6
    vm = math.sqrt(100.0 + 3.6 * xm)
    by_hand = (vm - 10.0) / 1.8 + (vm - 4.0) / 2.0 + 20.0 / 4.0
    assert time_to_clear(x, cap, 10.0, 1.8, 2.0) == pytest.approx(by_hand, rel=2e-3)
    assert by_hand < 50.0 / 4.0 - 3.0
    # a speed above the envelope at the start is braked down to it
    assert time_to_clear(x, cap, 20.0, 1.8, 2.0) == pytest.approx(time_to_clear(x, cap, 11.66, 1.8, 2.0), rel=1e-3)
    rng = np.random.default_rng(0)
    for _ in range(20):
        caps = rng.uniform(1.0, 15.0, 101)
        faster = caps + rng.uniform(0.0, 3.0, 101) * (rng.random(101) < 0.3)
        v0 = float(rng.uniform(0.0, 12.0))
        t = time_to_clear(x, caps, v0, 1.8, 2.0)
        assert time_to_clear(x, faster, v0, 1.8, 2.0) <= t + 1e-9
        assert t >= 50.0 / caps.max() - 1e-9


def test_a_pass_waits_only_for_oncoming_cars_that_come_into_the_oncoming_lane():
    """Ego._pass_conflicts: a car on a lane before the junction ahead conflicts with a pass only if it turns
    into the oncoming lane (`Occupancy.next_fid`); one turning elsewhere does not, and one whose turn is
    not known is counted."""
    net = network_for("us-ma-boston", 0, NetworkConfig())

    def upstream(ln):  # (connector into the oncoming lane, the lane before it, another connector from there)
        for pred in net.lanes[ln.oncoming_fid].predecessors:
            for pp in net.lanes[pred].predecessors:
                other = [f for f in net.lanes[pp].successors if f != pred]
                if other:
                    return pred, pp, other[0]
        return None

    lane = next(ln for ln in net.lanes.values() if ln.kind == "lane" and ln.oncoming_fid is not None
                and ln.length > 80.0 and not ln.crosswalks and upstream(ln) is not None)
    pred, pp, other = upstream(lane)
    ego = Ego(net, lane.fid, 10.0, 0.0, ExpertConfig(), np.random.default_rng(0))
    onc = net.lanes[lane.oncoming_fid]
    occ = Occupancy()
    occ.add(pp, net.lanes[pp].length - 5.0, 10.0, 4.6, 7)  # 5 m before its line at 10 m/s
    zone = (15.0, lane.length - 10.0)  # a pass up to 10 m before the junction, from a standstill
    assert ego._pass_conflicts(lane, onc, *zone, occ)
    occ.next_fid[7] = pred
    assert ego._pass_conflicts(lane, onc, *zone, occ)
    occ.next_fid[7] = other
    assert not ego._pass_conflicts(lane, onc, *zone, occ)


def test_the_expert_queues_behind_an_obstacle_it_cannot_pass(monkeypatch):
    """Behind a broken-down car it cannot pass (here: every pass ruled out, as by a stream of oncoming cars),
    the expert stands at the passing distance (~9 m) for static_wait_s, then pulls up to the normal standing
    gap (3 m) and tries no pass; where the pass is possible it goes round."""
    net = network_for("us-ma-boston", 0, NetworkConfig())
    lane = next(ln for ln in net.lanes.values() if ln.kind == "lane" and ln.oncoming_fid is not None
                and ln.length > 110.0 and np.abs(ln.curvature).max() < 2e-3 and not ln.crosswalks
                and len(net.roadblocks[ln.group_fid].lane_fids) == 1)

    def drive(cfg: ExpertConfig, seconds: float) -> list[tuple[float, float, str]]:
        ego = Ego(net, lane.fid, 5.0, 6.0, cfg, np.random.default_rng(0))
        x, y, h = ego.path.pose_at(70.0)
        objs = {"xy": np.array([[x, y]]), "yaw": np.array([h]), "size": np.array([[4.6, 1.9, 1.6]]),
                "vxy": np.zeros((1, 2)), "static": np.ones(1, bool), "is_vru": np.zeros(1, bool),
                "ident": np.array([5]), "name": np.array(["vehicle"], dtype=object)}
        out = []
        for step in range(int(seconds * 10)):
            ego.step(step * 0.1, 0.1, objs, Occupancy(), {}, {}, decide=(step % 5 == 0))
            out.append((step * 0.1, 70.0 - 2.3 - ego.s - EGO_FRONT_M, ego.maneuver))  # bumper gap
        return out

    monkeypatch.setattr(Ego, "_pass_conflicts", lambda self, *a: True)
    cfg = ExpertConfig(static_wait_s=6.0)
    run = drive(cfg, 40.0)
    rest = next(t for t, g, m in run if g < cfg.idm.min_gap_m + cfg.static_extra_gap_m + 1.0 and
                run[int(round(t * 10)) + 1][1] > g - 0.02)  # came (almost) to rest at the passing distance
    waiting = [g for t, g, m in run if rest + 1.0 < t < rest + cfg.static_wait_s - 0.5]
    assert min(waiting) > cfg.idm.min_gap_m + cfg.static_extra_gap_m - 1.0
    assert run[-1][1] == pytest.approx(cfg.idm.min_gap_m, abs=0.6) and not any(m for _, _, m in run)
    never = drive(ExpertConfig(static_wait_s=1e9), 40.0)
    assert never[-1][1] > cfg.idm.min_gap_m + cfg.static_extra_gap_m - 1.0
    monkeypatch.undo()
    assert any(m == "overtake" for _, _, m in drive(cfg, 20.0))


def test_a_left_turn_yields_to_oncoming_cars_waiting_at_their_set_back_line():
    """Oncoming cars standing at their stop line (set back LIT_STOP_SETBACK_M from the junction) go first
    when the light turns green; a queue further back, or a car more than gap_s away, does not hold the turn."""
    net = network_for("us-ma-boston", 0, NetworkConfig())
    left = next(ln for ln in net.lanes.values() if ln.turn == "left" and ln.lit
                and any(net.lanes[f].kind == "lane" for f in ln.yield_to))
    onc = net.lanes[next(f for f in left.yield_to if net.lanes[f].kind == "lane")]

    def yields(dist_m: float, v: float) -> bool:
        occ = Occupancy()
        occ.add(onc.fid, onc.length - dist_m - 2.3, v, 4.6, 5)  # front dist_m short of the lane's end
        return must_yield(net, left.fid, occ, -1)

    assert yields(LIT_STOP_SETBACK_M + 0.5, 0.0)  # waiting at the line: the old rule let the turn go
    assert not yields(20.0, 0.0)
    assert yields(40.0, 10.0) and not yields(60.0, 10.0)  # within 4 m + 5 s at 10 m/s, or not


def test_a_left_turn_yields_to_an_oncoming_car_in_the_junction_until_it_has_crossed_the_turn():
    """A car on an oncoming straight connector holds the permissive left turn while its rear is short of the
    last point where the two centre lines come within LEFT_CONFLICT_M (`yield_clear_s`), and no longer once it
    is past it: it is going away from the turn (the old rule held the turn until it had left the junction)."""
    net = network_for("us-ma-boston", 0, NetworkConfig())
    left = next(ln for ln in net.lanes.values() if ln.turn == "left" and ln.lit
                and any(net.lanes[f].turn == "straight" for f in ln.yield_to))
    onc = net.lanes[next(f for f in left.yield_to if net.lanes[f].turn == "straight")]
    clear = yield_clear_s(net, left.fid, onc.fid)
    d = np.linalg.norm(onc.xy[:, None] - left.xy[None], axis=-1).min(axis=1)
    assert 0.0 < clear < onc.length - 5.0 and d[onc.s <= clear].min() < LEFT_CONFLICT_M <= d[onc.s > clear].min()

    def yields(rear_s: float) -> bool:
        occ = Occupancy()
        occ.add(onc.fid, rear_s + 2.3, 8.0, 4.6, 5)
        return must_yield(net, left.fid, occ, -1)

    assert yields(0.0) and yields(clear - 0.5)
    assert not yields(clear + 0.5) and not yields(onc.length - 4.0)


def test_through_a_two_lane_corner_the_expert_follows_the_car_ahead_in_the_next_lane():
    """`corner_twin_leader`: on the way into a turn that has a parallel twin (a two-lane road rounding a
    corner), the vehicles ahead on the twin, on the lane before it bound for it, or just out of it are lined
    up by their distance to the corner's end (the twin's arc length scaled to the turn's); vehicles behind,
    bound elsewhere, standing before the twin, or with the turn more than CORNER_TWIN_LOOK_M ahead are not
    followed."""
    net = network_for("us-nv-las-vegas-strip", 49, NetworkConfig())
    turn = next(ln for ln in net.lanes.values() if ln.kind == "connector" and corner_twins(net, ln.fid))
    twin = net.lanes[corner_twins(net, turn.fid)[0]]
    assert twin.turn == turn.turn and twin.predecessors[0] != turn.predecessors[0]
    assert net.lanes[twin.successors[0]].group_fid == net.lanes[turn.successors[0]].group_fid
    assert turn.fid in corner_twins(net, twin.fid)
    entry = net.lanes[turn.predecessors[0]]
    path = LanePath(net, [entry.fid, turn.fid, turn.successors[0]])
    s = entry.length - 10.0  # the ego's centre 10 m before the corner
    occ = Occupancy()  # halfway round the twin: ahead by 10 m + half the turn
    occ.add(twin.fid, 0.5 * twin.length, 6.0, 4.6, 7)
    gap, v = corner_twin_leader(net, path, s, 4.6, -1, occ)
    assert gap == pytest.approx(10.0 + 0.5 * turn.length - 4.6, abs=1e-6) and v == 6.0
    for rear, seen in ((CORNER_TWIN_EXIT_M - 1.0, True), (CORNER_TWIN_EXIT_M + 1.0, False)):  # out of the twin
        occ = Occupancy()
        occ.add(twin.successors[0], rear + 2.3, 6.0, 4.6, 7)
        gap = corner_twin_leader(net, path, s, 4.6, -1, occ)[0]
        assert gap == (pytest.approx(10.0 + turn.length + rear + 2.3 - 4.6, abs=1e-6) if seen else np.inf)
    occ = Occupancy()  # 30 m back on the lane before the twin, bound for it: behind
    occ.add(twin.predecessors[0], net.lanes[twin.predecessors[0]].length - 30.0, 6.0, 4.6, 7)
    occ.next_fid[7] = twin.fid
    assert corner_twin_leader(net, path, s, 4.6, -1, occ)[0] == np.inf
    occ = Occupancy()  # alongside on the lane before the twin, bound for it: followed, with a negative gap
    occ.add(twin.predecessors[0], net.lanes[twin.predecessors[0]].length - 9.0, 6.0, 4.6, 7)
    occ.next_fid[7] = twin.fid
    gap, _ = corner_twin_leader(net, path, s, 4.6, -1, occ)
    assert gap == pytest.approx(1.0 - 4.6, abs=1e-6)  # 1 m ahead at the corner's start
    occ.next_fid[7] = -1
    assert corner_twin_leader(net, path, s, 4.6, -1, occ)[0] == np.inf
    far = entry.length - CORNER_TWIN_LOOK_M - 5.0
    occ.next_fid[7] = twin.fid
    assert corner_twin_leader(net, path, far, 4.6, -1, occ)[0] == np.inf
    occ = Occupancy()  # standing there (at a red light, say): the order is settled once it moves
    occ.add(twin.predecessors[0], net.lanes[twin.predecessors[0]].length - 9.0, 0.5, 4.6, 7)
    occ.next_fid[7] = twin.fid
    assert corner_twin_leader(net, path, s, 4.6, -1, occ)[0] == np.inf


def test_the_expert_drops_back_behind_a_car_rounding_a_two_lane_corner_beside_it(monkeypatch):
    """Approaching a two-lane corner with a car beside it and 1.5 m ahead in the next lane, the expert drops
    back and rounds the corner behind it (`corner_twin_leader`, `ExpertConfig.twin_idm`); without the rule it
    rounds the corner alongside or ahead."""
    net = network_for("us-nv-las-vegas-strip", 49, NetworkConfig())
    turn = next(ln for ln in net.lanes.values() if ln.kind == "connector" and corner_twins(net, ln.fid)
                and len(net.lanes[ln.predecessors[0]].successors) == 1 and net.lanes[ln.predecessors[0]].length > 60.0
                and net.lanes[net.lanes[corner_twins(net, ln.fid)[0]].predecessors[0]].length > 60.0)
    twin = net.lanes[corner_twins(net, turn.fid)[0]]
    entry, tentry = net.lanes[turn.predecessors[0]], net.lanes[twin.predecessors[0]]

    def ahead_at_the_corner() -> float:
        """How far (m, arc length from each corner's start) the car is ahead when the ego's centre enters."""
        ego = Ego(net, entry.fid, entry.length - 35.0, 6.0, ExpertConfig(), np.random.default_rng(0))
        car = LanePath(net, [tentry.fid, twin.fid, twin.successors[0]])
        s_car = tentry.length - 35.0 + 0.5 * (EGO_FRONT_M - EGO_REAR_M) + 1.5
        corner = ego.path.starts[list(ego.path.fids).index(turn.fid)]
        for step in range(200):
            _, fid, s_in = car.lane_at(s_car)
            occ = Occupancy()
            occ.add(fid, s_in, 6.0, 4.6, 9)
            if fid == tentry.fid:
                occ.next_fid[9] = twin.fid
            x, y, h = car.pose_at(s_car)
            objs = {"xy": np.array([[x, y]]), "yaw": np.array([h]), "size": np.array([[4.6, 1.9, 1.6]]),
                    "vxy": np.array([[6.0 * np.cos(h), 6.0 * np.sin(h)]]), "static": np.zeros(1, bool),
                    "is_vru": np.zeros(1, bool), "ident": np.array([9]), "name": np.array(["vehicle"], dtype=object)}
            ego.step(step * 0.1, 0.1, objs, occ, {}, {}, decide=(step % 5 == 0))
            s_car += 0.6
            centre = ego.s + 0.5 * (EGO_FRONT_M - EGO_REAR_M)
            if centre >= corner:
                return (s_car - tentry.length) * turn.length / twin.length - (centre - corner)
        raise AssertionError("the ego never reached the corner")

    clear = 0.5 * (EGO_FRONT_M + EGO_REAR_M + 4.6)  # centres this far apart: no overlap along the road
    assert ahead_at_the_corner() > clear + 1.0
    monkeypatch.setattr(expert_mod, "corner_twin_leader", lambda *a, **k: (np.inf, 0.0))
    assert ahead_at_the_corner() < clear


def test_a_committed_car_keeps_the_junction_busy_before_it_enters():
    """`traffic_state`: a vehicle committed to a lit connector (too close to stop) counts as inside the
    junction for the other phases, like one on the connector; one that can still stop does not."""
    net = network_for("us-ma-boston", 0, NetworkConfig())
    conn = next(ln for ln in net.lanes.values() if ln.kind == "connector" and ln.lit)
    pred = net.lanes[conn.predecessors[0]]
    far = max((ln for ln in net.lanes.values() if ln.kind == "lane" and ln.length > 60.0),
              key=lambda ln: float(np.hypot(*(ln.xy[0] - pred.xy[-1]))))
    ego = Ego(net, far.fid, 5.0, 0.0, ExpertConfig(), np.random.default_rng(0))
    car = Agent(3, "vehicle", np.array([4.6, 1.9, 1.6]), path=LanePath(net, [pred.fid, conn.fid]), v0=10.0)
    car.s, car.v = pred.length - 6.0, 8.0
    _, busy = traffic_state(net, [car], ego)
    assert conn.intersection_fid not in busy
    car.committed.add(conn.fid)
    occ, busy = traffic_state(net, [car], ego)
    assert busy[conn.intersection_fid] == {conn.phase} and occ.next_fid[3] == conn.fid


def test_a_car_turned_off_the_same_lane_is_in_the_way_until_clear_of_the_shared_start():
    """`lane_leader`: a car that has just turned onto another connector of the same lane still blocks the
    car behind (their connectors start as one) until its rear is DIVERGE_CLEAR_M into its connector."""
    net = network_for("us-ma-boston", 0, NetworkConfig())
    pred = next(ln for ln in net.lanes.values() if ln.kind == "lane" and len(ln.successors) >= 2)
    own, other = pred.successors[:2]
    path = LanePath(net, [pred.fid, own, net.lanes[own].successors[0]])
    s = pred.length - 8.0
    for rear, seen in ((1.0, True), (DIVERGE_CLEAR_M - 0.5, True), (DIVERGE_CLEAR_M + 0.5, False)):
        occ = Occupancy()
        occ.add(other, rear + 2.3, 2.0, 4.6, 4)
        gap, v = lane_leader(net, path, s, 4.6, -1, occ)
        if seen:
            assert gap == pytest.approx(pred.length + rear + 2.3 - s - 4.6) and v == 2.0
        else:
            assert gap == np.inf


def test_vehicles_start_able_to_stop_and_apart():
    """At the start of a log no vehicle is too fast to stop (at SPAWN_STOP_DECEL_MPS2) for a light that is
    red or turns red before it gets there, or for a permissive left turn, or past such a line; no parked car
    stands on the broken-down car or work zone."""
    net = network_for("us-nv-las-vegas-strip", 2, NetworkConfig())
    cfg = WorldConfig(lidar=False)
    checked = 0
    for seed in range(40):
        _, agents = _spawn(net, cfg, np.random.default_rng([2, seed]))
        for a in agents:
            if a.path is None or a.name != "vehicle" or len(a.path.fids) < 2 or not net.lanes[a.path.fids[1]].lit:
                continue
            nxt = net.lanes[a.path.fids[1]]
            to_line = a.path.starts[1] - LIT_STOP_SETBACK_M - a.s - 0.5 * a.size[0]
            if nxt.turn == "left" or net.light_state(nxt.fid, 0.0)[1] < 2.0 + to_line / max(a.v, 1.0):
                checked += 1
                assert to_line >= 0.5 and a.v ** 2 <= 2.0 * SPAWN_STOP_DECEL_MPS2 * (to_line - 0.5) + 1e-9
        static = [a for a in agents if a.path is None and a.walk is None]
        boxes = [_box(a.x, a.y, a.yaw, a.size) for a in static]
        for i in range(len(static)):
            for j in range(i + 1, len(static)):
                if static[i].name == "vehicle" or static[j].name == "vehicle":
                    assert not boxes[i].intersects(boxes[j])
    assert checked > 20


def _box(x: float, y: float, yaw: float, size) -> shapely.Polygon:
    return polygons_from_corners(box_corners(np.array([x, y, yaw, size[0], size[1]])))


def test_vehicles_never_overlap(city_sims):
    """In every logged frame no two vehicles' boxes overlap and none overlaps the ego (at junctions, where
    cars turn off, or at the start of a log), over 24 logs of two full-size cities."""
    _, _, results = city_sims
    for _, sim in results:
        for f, ob in enumerate(sim.frames_objects):
            e = sim.ego[sim.frame_steps[f]]
            ego = _ego_polygon(e[:3])
            boxes = [_box(float(p[0]), float(p[1]), float(h), sz)
                     for p, h, sz in zip(ob["xy"], ob["yaw"], ob["size"])]
            veh = [b for b, n in zip(boxes, ob["name"]) if n == "vehicle"]
            assert not any(ego.intersects(b) for b in boxes), f
            for i in range(len(veh)):
                assert not any(veh[i].intersects(veh[j]) for j in range(i + 1, len(veh))), f


def test_a_lane_drop_is_settled_on_the_approach_and_never_both_wait():
    """`lane_drop_leader`: two cars bound for the two connectors of a lane drop, on them or on the lanes
    before them, are lined up by their distance to the merge; over a sweep of offsets exactly one follows
    the other -- the one further from the merge, the higher id at a tie -- at the lined-up bumper gap
    (negative while they are alongside)."""
    net = network_for("us-nv-las-vegas-strip", 41, NetworkConfig())
    a_c, b_c = next((ln.fid, min(lane_drop_siblings(net, ln.fid))) for ln in net.lanes.values()
                    if ln.kind == "connector" and lane_drop_siblings(net, ln.fid))
    assert a_c in lane_drop_siblings(net, b_c) and net.lanes[a_c].successors == net.lanes[b_c].successors
    assert net.lanes[a_c].predecessors != net.lanes[b_c].predecessors
    paths = [LanePath(net, [net.lanes[c].predecessors[0], c, net.lanes[c].successors[0]]) for c in (a_c, b_c)]
    merge = [p.starts[2] for p in paths]  # the exit lane's start on each path
    length = 4.6
    for d_a in (40.0, 12.0):
        for offset in np.arange(-10.0, 10.01, 0.25):  # b's distance to the merge minus a's
            d = (d_a, d_a + offset)
            occ = Occupancy()
            for ident in (0, 1):
                k, fid, s_in = paths[ident].lane_at(merge[ident] - d[ident])
                occ.add(fid, s_in, 8.0, length, ident)
                if net.lanes[fid].kind == "lane":
                    occ.next_fid[ident] = (a_c, b_c)[ident]
            gaps = [lane_drop_leader(net, paths[ident], merge[ident] - d[ident], length, ident, occ)[0]
                    for ident in (0, 1)]
            follower = 1 if offset >= 0.0 else 0  # the one further from the merge (at a tie, id 1)
            assert gaps[1 - follower] == np.inf, (d_a, offset)
            assert gaps[follower] == pytest.approx(abs(offset) - length), (d_a, offset)
    occ = Occupancy()
    occ.add(a_c, net.lanes[a_c].length - 5.0, 3.0, length, 0)  # on its connector, 5 m from the merge
    assert lane_drop_leader(net, paths[1], merge[1] - 30.0, length, 1, occ) == (pytest.approx(25.0 - length), 3.0)
    assert lane_leader(net, paths[1], merge[1] - 30.0, length, 1, occ) == (pytest.approx(25.0 - length), 3.0)
    # one standing at its line (or in a queue) before its connector is not lined up: cars wait side by side
    pre_a = net.lanes[a_c].predecessors[0]
    d_a = net.lanes[a_c].length + LIT_STOP_SETBACK_M + 2.3
    for v, follows in ((0.0, False), (LANE_DROP_WAITING_MPS, True)):
        occ = Occupancy()
        occ.add(pre_a, net.lanes[pre_a].length - (d_a - net.lanes[a_c].length), v, length, 0)
        occ.next_fid[0] = a_c
        gap, _ = lane_drop_leader(net, paths[1], merge[1] - d_a - 10.0, length, 1, occ)
        assert (gap == pytest.approx(10.0 - length)) if follows else gap == np.inf


def test_a_leader_moving_off_caps_the_clear_time_as_it_gathers_speed():
    """`leader_envelope`: behind a vehicle moving off at 1.5 m/s and gathering 1 m/s^2, the ego (from a
    standstill, 1.8 m/s^2) clears 40 m of straight road in the time worked by hand: its own acceleration up
    to where the envelope is lower (3.6 x = 2.25 + 2 x at x = 1.40625 m), then the envelope's; held at the
    leader's speed, as the expert used to, it took over three times as long."""
    assert leader_envelope(np.array([-1.0, 0.0, 4.0]), 0.0, 1.0) == pytest.approx([1.5, 1.5, math.sqrt(10.25)])
    x = np.arange(0.0, 40.001, 0.05)
    t = time_to_clear(x, np.minimum(15.0, leader_envelope(x, 1.5, 1.0)), 0.0, 1.8, 2.0)
    x1 = 2.25 / 1.6
    by_hand = math.sqrt(2.0 * x1 / 1.8) + (math.sqrt(2.25 + 80.0) - math.sqrt(2.25 + 2.0 * x1)) / 1.0
    assert t == pytest.approx(by_hand, rel=0.01)
    assert time_to_clear(x, np.full(len(x), 1.5), 0.0, 1.8, 2.0) > 3.0 * t
