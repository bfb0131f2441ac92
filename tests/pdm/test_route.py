"""Route correction, route lanes, starting lane, Dijkstra centerline and PDMPath (NAVSIM PDM internals)."""
from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings, strategies as st

from pipelines.pdm import route as R
from pipelines.pdm.cache import drivable_map, initial_state
from pipelines.pdm.metrics import box_corners, polygons_from_corners
from pipelines.pdm.pdm_closed import ego_boxes

from functools import lru_cache
from pathlib import Path

LOG_NAME = "2021.09.07.00.00.00_veh-99_00001_00020"
TOKENS = ("3117be3416acbba3", "1ad9b974c7ee29d6", "ec1119b75b6c2527", "4d27ec1826a0c0f6", "7a4331da0d82dbd4",
          "8fc5d92daf88e736", "a6cf070c240e020b")


@lru_cache(maxsize=2)
def fixture_windows(root: str):
    from pipelines.scenes.filters import SceneFilter, scene_windows
    from pipelines.scenes.logs import read_log
    log = read_log(Path(root) / "navsim_logs" / "mini" / f"{LOG_NAME}.pkl")
    return {w.token: w for w in scene_windows(log, SceneFilter(frame_interval=1))}


def fixture_map(root: Path):
    from pipelines.scenes.maps import load_map
    return load_map(root / "maps", "us-nv-las-vegas-strip")


@pytest.fixture(scope="module")
def scene(fixture_root):
    w = fixture_windows(str(fixture_root))["3117be3416acbba3"]
    return w, fixture_map(fixture_root)


def test_route_lanes_and_centerline_match_navsim(scene):
    w, nmap = scene
    pose = initial_state(w)[:3]
    route = R.load_route(nmap, w.current_frame.roadblock_ids, token=w.token)
    ids = R.correct_route(nmap, pose, route)
    assert ids == ["1001", "3001", "1004"]
    corrected = R.load_route(nmap, ids)
    assert corrected.lane_ids == ("2001", "2002", "4001", "4002", "2007", "2008")
    box = ego_boxes(pose)
    dmap = drivable_map(nmap, box[:2], 100.0)
    start = R.starting_lane(corrected, pose, box[:2], polygons_from_corners(box_corners(box)), dmap.tokens, dmap.tree)
    assert start.id == "2001"
    raw, plan = R.centerline_path(nmap, corrected, start)
    assert plan == ["2001", "4001", "2007"]
    path = R.PDMPath(raw)
    assert raw.shape == (273, 3)
    assert path.length == pytest.approx(270.0, abs=1e-6)


def test_route_starting_at_the_connector_gets_the_ego_roadblock_prepended(scene):
    """Upstream: a route beginning at connector 3001 is corrected to ['1001', '3001', '1004']."""
    w, nmap = scene
    pose = initial_state(w)[:3]
    route = R.load_route(nmap, ["3001", "1004"])
    assert R.correct_route(nmap, pose, route) == ["1001", "3001", "1004"]


def test_gap_between_route_blocks_is_bridged(scene):
    w, nmap = scene
    pose = initial_state(w)[:3]
    route = R.load_route(nmap, ["1001", "1004"])  # connector 3001 missing between them
    assert R.correct_route(nmap, pose, route) == ["1001", "3001", "1004"]


def test_missing_route_ids_raise_typed_errors(scene):
    _, nmap = scene
    with pytest.raises(R.RouteError, match="not in the map"):
        R.load_route(nmap, ["1001", "999999"], token="tok")
    with pytest.raises(R.RouteError, match="no route"):
        R.load_route(nmap, [], token="tok")


def test_bfs_backward_and_forward(scene):
    _, nmap = scene
    path, found = R.bfs_roadblocks(nmap, "1004", ["1001"], 15, forward=False)
    assert found and [b.id for b in path] == ["1001", "3001", "1004"]
    path, found = R.bfs_roadblocks(nmap, "1001", ["1004"], 30, forward=True)
    assert found and [b.id for b in path][0] == "1001" and path[-1].id == "1004"
    _, found = R.bfs_roadblocks(nmap, "1001", ["1004"], 1, forward=True)
    assert not found


def _path(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    steps = rng.uniform(0.5, 2.0, size=(n, 1)) * np.stack([np.cos(np.cumsum(rng.normal(0, 0.2, n))),
                                                           np.sin(np.cumsum(rng.normal(0, 0.2, n)))], axis=1)
    xy = np.cumsum(steps, axis=0)
    h = np.arctan2(np.diff(xy[:, 1]), np.diff(xy[:, 0]))
    return np.column_stack([xy, np.append(h, h[-1])])


@settings(max_examples=25, deadline=None)
@given(n=st.integers(3, 30), seed=st.integers(0, 10_000), frac=st.floats(0.0, 1.0))
def test_pdm_path_interpolate_then_project_is_identity(n, seed, frac):
    path = R.PDMPath(_path(n, seed))
    s = frac * path.length
    pose = path.interpolate([s])[0]
    back = float(path.project(shapely.Point(pose[0], pose[1])))
    assert back == pytest.approx(max(s, R.PATH_MIN_DISTANCE_M), abs=1e-6) or \
        np.hypot(*(path.interpolate([back])[0, :2] - pose[:2])) < 1e-6  # self-touching paths project elsewhere


def test_pdm_path_clips_and_hits_vertices():
    raw = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, np.pi / 2]])
    path = R.PDMPath(raw)  # a duplicated vertex, as where two lanes join
    assert path.length == pytest.approx(2.0)
    out = path.interpolate([-1.0, 0.5, 1.0, 1.5, 5.0])
    np.testing.assert_allclose(out[:, :2], [[1e-5, 0], [0.5, 0], [1, 0], [1, 0.5], [1, 1]], atol=1e-12)
    assert np.all(np.isfinite(out))
    # upstream's fast path keeps only the vertices in range (here the duplicated corner: length 0)
    assert path.substring(0.5, 1.5).length == pytest.approx(0.0)
    assert path.substring(0.0, 1.5).length == pytest.approx(1.0)
    assert path.substring(0.2, 0.4).length == pytest.approx(0.2)  # < 2 vertices: shapely's substring


def test_parallel_path_offsets_to_the_left():
    raw = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    np.testing.assert_allclose(R.parallel_path(raw, 1.0)[:, :2], [[0, 1], [10, 1]], atol=1e-12)
    np.testing.assert_allclose(R.parallel_path(raw, -1.0)[:, 1], [-1, -1], atol=1e-12)
