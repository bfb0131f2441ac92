"""`cddrive extract`: NAVSIM's expert trajectories, vectorised per log; bad input; outputs; CLI."""
import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from typer.testing import CliRunner

from pipelines.core.errors import (ConfigError, DataFormatError, EmptySelectionError, InvalidTrajectoryError)
from pipelines.core.executors import ExecutorConfig
from pipelines.core.failures import read_failures
from pipelines.core.geometry import quaternion_from_yaw, wrap_angle
from pipelines.core.manifest import read_manifest
from pipelines.scenes.filters import SceneFilter, Split, resolve_split
from pipelines.scenes.logs import write_log
from pipelines.scenes.model import CAMERA_NAMES, Camera, Frame, Log, SceneWindow
from vocab import extract as extract_mod
from vocab.extract import ExtractConfig, extract_log, run_extract, sidecar_paths, window_trajectories
from vocab.trajectories import read_trajectories

SERIAL = ExecutorConfig(kind="serial")
FIXTURE_TOKENS = ["3117be3416acbba3", "1ad9b974c7ee29d6", "ec1119b75b6c2527", "4d27ec1826a0c0f6",
                  "7a4331da0d82dbd4", "8fc5d92daf88e736", "a6cf070c240e020b"]


def make_frames(name, n_frames, seed=0, poses=None, route=True):
    rng = np.random.default_rng(seed)
    if poses is None:
        yaw = np.cumsum(rng.normal(0, 0.05, n_frames)) + rng.uniform(-3, 3)
        speed = rng.uniform(0, 15, n_frames)
        x = 1000 + np.cumsum(speed * np.cos(yaw) * 0.5)
        y = 2000 + np.cumsum(speed * np.sin(yaw) * 0.5)
        poses = np.stack([x, y, yaw], axis=1)
    frames = []
    for i in range(n_frames):
        cmd = np.zeros(4, dtype=np.int64)
        cmd[i % 4] = 1
        frames.append(Frame(
            token=f"{seed:06x}{i:010x}", timestamp_us=10**15 + 500_000 * i, log_name=name,
            map_location="us-nv-las-vegas-strip", scene_token="s", roadblock_ids=("1",) if route else (),
            traffic_lights=(), ego_translation=np.array([poses[i, 0], poses[i, 1], 0.0]),
            ego_rotation=quaternion_from_yaw(poses[i, 2]), ego_dynamic_state=np.array([i, 0.5, -1.0, 0.1]),
            driving_command=cmd, annotations=None, lidar_path="", cameras={c: Camera(None) for c in CAMERA_NAMES}))
    return frames


def write_logs(root, specs):
    """specs: list of (name, n_frames, seed). Returns the log dir."""
    log_dir = root / "navsim_logs" / "t"
    for name, n, seed in specs:
        write_log(log_dir / f"{name}.pkl", make_frames(name, n, seed))
    return log_dir


def split_of(log_dir, **filter_kwargs):
    return Split(name="t", data_split="t", log_dir=log_dir, scene_filter=SceneFilter(frame_interval=1, **filter_kwargs),
                 source="test")


# ------------------------------------------------------------------ NAVSIM parity
def test_fixture_matches_upstream_scene_loader(fixture_root, tmp_path):
    split = dataclasses.replace(resolve_split("mini", fixture_root), scene_filter=SceneFilter(frame_interval=1))
    run_extract(split, tmp_path / "x.parquet", executor=SERIAL)
    t = read_trajectories(tmp_path / "x.parquet")
    assert t.tokens.tolist() == FIXTURE_TOKENS
    first = t.future[0]
    assert np.allclose(first, np.stack([np.arange(1, 9) * 5.0, np.zeros(8), np.zeros(8)], 1), atol=1e-6)
    assert np.allclose(t.history[0], [[-15, 0, 0], [-10, 0, 0], [-5, 0, 0], [0, 0, 0]], atol=1e-6)
    assert np.allclose(t.velocity[0], [10, 0]) and t.driving_command[0] == 1
    assert t.driving_command_onehot[0].tolist() == [0, 1, 0, 0]
    # Default (non-overlapping) windows: one scene.
    run_extract(resolve_split("mini", fixture_root), tmp_path / "y.parquet", executor=SERIAL)
    assert read_trajectories(tmp_path / "y.parquet").tokens.tolist() == ["3117be3416acbba3"]


@settings(max_examples=20, deadline=None)
@given(n_frames=st.integers(14, 40), seed=st.integers(0, 10_000), n=st.integers(1, 10), h=st.integers(1, 4))
def test_vectorised_equals_per_scene_navsim(n_frames, seed, n, h):
    """Batch result == stack of SceneWindow.future_trajectory / history_trajectory per scene, to the bit (both
    are NAVSIM's numbers: one (n, 3) block converted per scene)."""
    log = Log("l", tuple(make_frames("l", n_frames, seed)))
    sf = SceneFilter(num_history_frames=h, num_future_frames=10, frame_interval=1)
    table, failures = extract_log(log, sf, n)
    windows = [SceneWindow(log, s, h, 10) for s in range(0, n_frames - (h + 10) + 1)]
    assert not failures and table.tokens.tolist() == [w.token for w in windows]
    assert np.array_equal(table.future, np.stack([w.future_trajectory(n) for w in windows]))
    assert np.array_equal(table.history, np.stack([w.history_trajectory() for w in windows]))
    assert np.allclose(table.velocity, log.ego_velocity[[w.current_index for w in windows]])


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), dx=st.floats(-1e4, 1e4), dy=st.floats(-1e4, 1e4), dyaw=st.floats(-3.1, 3.1))
def test_local_trajectories_invariant_to_global_rigid_motion(seed, dx, dy, dyaw):
    ego = Log("l", tuple(make_frames("l", 20, seed))).ego_pose
    c, s = np.cos(dyaw), np.sin(dyaw)
    moved = np.stack([c * ego[:, 0] - s * ego[:, 1] + dx, s * ego[:, 0] + c * ego[:, 1] + dy,
                      wrap_angle(ego[:, 2] + dyaw)], axis=1)
    cur = np.arange(3, 10)
    f1, h1 = window_trajectories(ego, cur, 4, 8)
    f2, h2 = window_trajectories(moved, cur, 4, 8)
    assert np.allclose(f1[..., :2], f2[..., :2], atol=1e-6) and np.allclose(h1[..., :2], h2[..., :2], atol=1e-6)
    assert np.allclose(wrap_angle(f1[..., 2] - f2[..., 2]), 0, atol=1e-9)


# ------------------------------------------------------------------ filters and selection
def test_tokens_has_route_and_max_scenes(tmp_path):
    log_dir = write_logs(tmp_path, [("b", 20, 2), ("a", 20, 1)])
    all_ = run_extract(split_of(log_dir), tmp_path / "all.parquet", executor=SERIAL)
    assert all_.n_scenes == 14
    t = read_trajectories(tmp_path / "all.parquet")
    assert t.log_names.tolist() == ["a"] * 7 + ["b"] * 7  # sorted log order
    pick = tuple(t.tokens[[1, 9]])
    run_extract(split_of(log_dir, tokens=pick), tmp_path / "tok.parquet", executor=SERIAL)
    assert read_trajectories(tmp_path / "tok.parquet").tokens.tolist() == list(pick)
    run_extract(split_of(log_dir, max_scenes=9), tmp_path / "max.parquet", executor=SERIAL)
    assert read_trajectories(tmp_path / "max.parquet").tokens.tolist() == t.tokens[:9].tolist()


def test_empty_selection_says_so(tmp_path):
    log_dir = write_logs(tmp_path, [("a", 20, 1)])
    with pytest.raises(EmptySelectionError, match="selected no scenes"):
        run_extract(split_of(log_dir, tokens=("0" * 16,)), tmp_path / "x.parquet", executor=SERIAL)
    assert not (tmp_path / "x.parquet").exists()
    short = write_logs(tmp_path / "short", [("s", 10, 1)])
    with pytest.raises(EmptySelectionError, match="14 frames"):
        run_extract(split_of(short), tmp_path / "y.parquet", executor=SERIAL)


def test_too_many_poses_is_a_config_error(tmp_path):
    log_dir = write_logs(tmp_path, [("a", 20, 1)])
    with pytest.raises(ConfigError, match="num_future_frames = 10"):
        run_extract(split_of(log_dir), tmp_path / "x.parquet", ExtractConfig(num_poses=11), executor=SERIAL)


# ------------------------------------------------------------------ bad input
def _nan_log(log_dir, name="n", frame=12):
    frames = make_frames(name, 20, 5)
    frames[frame] = dataclasses.replace(frames[frame], ego_translation=np.array([np.nan, 0.0, 0.0]))
    write_log(log_dir / f"{name}.pkl", frames)
    return frames


def test_nan_pose_names_scene_token(tmp_path):
    log_dir = write_logs(tmp_path, [("a", 20, 1)])
    frames = _nan_log(log_dir, frame=12)
    with pytest.raises(InvalidTrajectoryError) as exc:
        run_extract(split_of(log_dir), tmp_path / "x.parquet", executor=SERIAL)
    # Frame 12 is the 8th future pose of the scene whose current frame is 4 (the first affected).
    assert frames[4].token in str(exc.value) and "--skip-bad" in str(exc.value)
    assert not (tmp_path / "x.parquet").exists()


def test_skip_bad_records_corrupt_log_and_nan_scenes(tmp_path):
    log_dir = write_logs(tmp_path, [("a", 20, 1)])
    frames = _nan_log(log_dir, frame=12)
    data = (log_dir / "a.pkl").read_bytes()
    (log_dir / "c.pkl").write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(DataFormatError, match="c.pkl"):
        run_extract(split_of(log_dir), tmp_path / "x.parquet", executor=SERIAL)
    res = run_extract(split_of(log_dir), tmp_path / "x.parquet", ExtractConfig(skip_bad=True), executor=SERIAL)
    failures = read_failures(res.failures_path)
    items = {f.item for f in failures}
    # Scenes with current frame 4..9 see frame 12 in their future (current+1..current+8) or history.
    bad_tokens = {frames[c].token for c in range(4, 10)}
    assert bad_tokens <= items and any(i.endswith("c.pkl") for i in items)
    assert {f.error_type for f in failures} == {"InvalidTrajectoryError", "DataFormatError"}
    kept = read_trajectories(tmp_path / "x.parquet")
    assert len(kept) == 7 + 7 - len(bad_tokens) and not (bad_tokens & set(kept.tokens))
    assert res.n_scenes == len(kept)
    assert read_manifest(sidecar_paths(tmp_path / "x.parquet")[1]).counts["failed_logs"] == 1


def test_process_pool_gives_same_table_as_serial(tmp_path):
    log_dir = write_logs(tmp_path, [(f"l{i}", 18 + i, i) for i in range(4)])
    run_extract(split_of(log_dir), tmp_path / "s.parquet", executor=SERIAL)
    run_extract(split_of(log_dir), tmp_path / "p.parquet", executor=ExecutorConfig(kind="process", workers=2))
    a, b = read_trajectories(tmp_path / "s.parquet"), read_trajectories(tmp_path / "p.parquet")
    assert a.tokens.tolist() == b.tokens.tolist() and np.array_equal(a.future, b.future)


# ------------------------------------------------------------------ outputs
def test_directory_output_shards_and_replacement(tmp_path):
    log_dir = write_logs(tmp_path, [("a", 20, 1), ("b", 20, 2)])
    out = tmp_path / "out"
    res = run_extract(split_of(log_dir), out, ExtractConfig(shard_rows=4), executor=SERIAL)
    assert sorted(p.name for p in out.iterdir()) == ["failures.parquet", "manifest.json"] + [
        f"part-{i:05d}.parquet" for i in range(4)]
    assert len(read_trajectories(out)) == res.n_scenes == 14
    m = read_manifest(out, stage="extract")
    assert m.dims == {"num_poses": 8, "num_history_poses": 4, "interval_s": 0.5} and m.counts["scenes"] == 14
    # Rerun with fewer scenes: the directory is replaced as a whole (no stale shards).
    run_extract(split_of(log_dir, max_scenes=3), out, ExtractConfig(shard_rows=4), executor=SERIAL)
    assert len(list(out.glob("part-*.parquet"))) == 1 and len(read_trajectories(out)) == 3
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(ConfigError, match="not an extract output"):
        run_extract(split_of(log_dir), other, executor=SERIAL)
    assert (other / "keep.txt").exists()


def test_interrupted_write_leaves_previous_output(tmp_path, monkeypatch):
    log_dir = write_logs(tmp_path, [("a", 20, 1)])
    target = tmp_path / "x.parquet"
    run_extract(split_of(log_dir), target, executor=SERIAL)
    before = target.read_bytes()
    out_dir = tmp_path / "d"
    run_extract(split_of(log_dir), out_dir, executor=SERIAL)

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(extract_mod, "write_failures", boom)
    with pytest.raises(KeyboardInterrupt):
        run_extract(split_of(log_dir, max_scenes=2), out_dir, executor=SERIAL)
    assert len(read_trajectories(out_dir)) == 7  # the old directory, untouched
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary leftovers
    monkeypatch.setattr(extract_mod, "write_trajectories", boom)
    with pytest.raises(KeyboardInterrupt):
        run_extract(split_of(log_dir, max_scenes=2), target, executor=SERIAL)
    assert target.read_bytes() == before


# ------------------------------------------------------------------ CLI
def _cli(args):
    from cddrive_cli.app import app
    return CliRunner().invoke(app, args)


def test_cli_extract_then_build_vocab(tmp_path):
    write_logs(tmp_path / "root", [("a", 30, 1), ("b", 30, 2)])
    (tmp_path / "f.yaml").write_text("frame_interval: 1\n")
    common = ["--data-root", str(tmp_path / "root"), "--scene-filter", str(tmp_path / "f.yaml"), "--data-split", "t"]
    r = _cli(["extract", "--split", "t", "--out", str(tmp_path / "e.parquet"), "--executor", "serial", *common])
    assert r.exit_code == 0, r.output
    assert "scenes" in r.output and "34" in r.output
    r = _cli(["build-vocab", "--trajectories", str(tmp_path / "e.parquet"), "--out", str(tmp_path / "v"),
              "--k", "5", "--no-png"])
    assert r.exit_code == 0, r.output
    assert "min-ADE to the nearest entry" in r.output and "K=5 entries" in r.output and (tmp_path / "v" / "vocabulary.npy").is_file()
    assert np.load(tmp_path / "v" / "vocabulary.npy").shape == (5, 8, 3)
    r = _cli(["build-vocab", "--trajectories", str(tmp_path / "e.parquet"), "--out", str(tmp_path / "v2"),
              "--k", "500"])
    assert r.exit_code == 2 and "only 34 trajectories" in r.output


def test_cli_unknown_split_and_missing_root(tmp_path):
    (tmp_path / "root").mkdir()
    r = _cli(["extract", "--split", "nosuch", "--out", str(tmp_path / "e.parquet"), "--data-root",
              str(tmp_path / "root")])
    assert r.exit_code == 2 and "unknown split 'nosuch'" in r.output
