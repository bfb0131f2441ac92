"""Benchmark `cddrive extract`: 100,000 scenes in under 5 minutes on 2 cores, including reading the pickles.

Generates (once, cached under --work) OpenScene-format logs with enough frames for the requested number of
scenes (NAVSIM windows 4 + 10, frame_interval 1, so a log of F frames has F - 13 scenes), written
through `pipelines.scenes.logs.write_log` from frames built directly (8 cameras with calibration, boxes,
traffic lights; no synthetic world). Then times, in the same process:

  baseline  NAVSIM's way, per scene, in one process, on a subset of the logs (--baseline-fraction):
            "lean": load the frame dicts; for every scene read each frame dict's ego2global
            translation/rotation, take the quaternion's yaw, and convert the future poses to the current
            frame one scene at a time (as `Scene.get_future_trajectory` does);
            "scene objects": as NAVSIM's SceneLoader.get_scene_from_token + get_future_trajectory, build
            the typed frames of every scene's 14-frame window from the dicts (per scene, so each frame is
            parsed up to 14 times), then the per-scene transform;
  cddrive   `vocab.extract.run_extract` over all logs (process pool, --workers), writing the Parquet file.

Usage:  python benchmarks/bench_extract.py [--scenes 100000] [--workers 2] [--work /tmp/cddrive-bench-extract]
"""
from __future__ import annotations

import argparse
import math
import pickle
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines.core.executors import ExecutorConfig  # noqa: E402
from pipelines.core.geometry import quaternion_from_yaw  # noqa: E402
from pipelines.scenes.filters import SceneFilter, Split  # noqa: E402
from pipelines.scenes.logs import write_log  # noqa: E402
from pipelines.scenes.model import CAMERA_NAMES, Annotations, Camera, Frame  # noqa: E402
from vocab.extract import ExtractConfig, run_extract  # noqa: E402

FRAMES_PER_LOG = 113  # 100 scenes per log with 4 + 10 windows at frame_interval 1
BOXES_PER_FRAME = 30


def make_log_frames(log_name: str, n_frames: int, rng: np.random.Generator) -> list[Frame]:
    """Frames of one plausible drive (speed and yaw-rate random walks) with boxes and 8 cameras."""
    dt = 0.5
    speed = np.clip(8 + np.cumsum(rng.normal(0, 0.6, n_frames)), 0, 20)
    yaw_rate = np.clip(np.cumsum(rng.normal(0, 0.03, n_frames)), -0.3, 0.3)
    yaw = np.cumsum(yaw_rate * dt) + rng.uniform(-np.pi, np.pi)
    x = 664000 + np.cumsum(speed * np.cos(yaw) * dt)
    y = 3997000 + np.cumsum(speed * np.sin(yaw) * dt)
    quats = quaternion_from_yaw(yaw)
    accel = np.gradient(speed, dt)
    tokens = [f"{v:016x}" for v in rng.integers(0, 2**63, n_frames)]
    rot, trans, intr, dist = np.eye(3), np.zeros(3), np.eye(3) * 1000, np.zeros(5)
    frames = []
    for i in range(n_frames):
        cams = {c: Camera(f"{log_name}/{c}/{tokens[i]}.jpg", rot, trans, intr, dist) for c in CAMERA_NAMES}
        boxes = rng.normal(0, 20, (BOXES_PER_FRAME, 7))
        names = np.array(["vehicle"] * BOXES_PER_FRAME)
        ann = Annotations(boxes, names, rng.normal(0, 3, (BOXES_PER_FRAME, 3)),
                          np.array([f"i{i}_{j}" for j in range(BOXES_PER_FRAME)], dtype=object),
                          np.array([f"t{j}" for j in range(BOXES_PER_FRAME)], dtype=object))
        cmd = np.zeros(4, dtype=np.int64)
        cmd[1 if abs(yaw_rate[i]) < 0.1 else (0 if yaw_rate[i] > 0 else 2)] = 1
        frames.append(Frame(
            token=tokens[i], timestamp_us=1_630_000_000_000_000 + 500_000 * i, log_name=log_name,
            map_location="us-nv-las-vegas-strip", scene_token=tokens[0], roadblock_ids=("1001", "3001", "1004"),
            traffic_lights=((4001, False), (4009, True)), ego_translation=np.array([x[i], y[i], 0.0]),
            ego_rotation=quats[i], ego_dynamic_state=np.array([speed[i], 0.0, accel[i], 0.0]),
            driving_command=cmd, annotations=ann, lidar_path=f"{log_name}/MergedPointCloud/{tokens[i]}.pcd",
            cameras=cams, frame_idx=i))
    return frames


def generate(log_dir: Path, n_logs: int, seed: int = 0) -> None:
    existing = sorted(log_dir.glob("*.pkl")) if log_dir.is_dir() else []
    if len(existing) == n_logs:
        return
    log_dir.mkdir(parents=True, exist_ok=True)
    for p in existing:
        p.unlink()
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    for i in range(n_logs):
        name = f"2021.01.01.00.00.00_veh-00_{i:05d}_{i + 1:05d}"
        write_log(log_dir / f"{name}.pkl", make_log_frames(name, FRAMES_PER_LOG, rng))
    print(f"generated {n_logs} logs x {FRAMES_PER_LOG} frames in {time.perf_counter() - t0:.1f} s", file=sys.stderr)


def _yaw(q) -> float:
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def baseline(paths: list[Path], h: int = 4, f: int = 10, n: int = 8) -> int:
    """NAVSIM-style: per scene, per frame dict access, then one relative transform per scene."""
    count = 0
    for path in paths:
        with open(path, "rb") as fh:
            dicts = pickle.load(fh)
        for start in range(0, len(dicts) - (h + f) + 1):
            window = dicts[start:start + h + f]
            if not window[h - 1]["roadblock_ids"]:
                continue
            poses = np.array([[d["ego2global_translation"][0], d["ego2global_translation"][1],
                               _yaw(d["ego2global_rotation"])] for d in window[h - 1:h + n]])
            origin = poses[0]
            c, s = math.cos(origin[2]), math.sin(origin[2])
            rel = poses[1:] - origin
            local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1],
                              np.mod(rel[:, 2] + np.pi, 2 * np.pi) - np.pi], axis=1)
            count += local.shape[0] == n
    return count


def baseline_scene_objects(paths: list[Path], h: int = 4, f: int = 10, n: int = 8) -> int:
    """NAVSIM-style with typed scenes: parse every frame of each scene's window, then transform."""
    from pipelines.scenes.logs import load_frame_dicts, parse_frame
    from pipelines.scenes.model import Log, SceneWindow
    count = 0
    for path in paths:
        dicts = load_frame_dicts(path)
        for start in range(0, len(dicts) - (h + f) + 1):
            frames = tuple(parse_frame(d) for d in dicts[start:start + h + f])
            if not frames[h - 1].roadblock_ids:
                continue
            traj = SceneWindow(Log(path.stem, frames), 0, h, f).future_trajectory(n)
            count += traj.shape[0] == n
    return count


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=100_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--work", type=Path, default=Path("/tmp/cddrive-bench-extract"))
    ap.add_argument("--baseline-fraction", type=float, default=0.1)
    args = ap.parse_args()

    per_log = FRAMES_PER_LOG - 13
    n_logs = math.ceil(args.scenes / per_log)
    log_dir = args.work / "navsim_logs" / "bench"
    generate(log_dir, n_logs)
    paths = sorted(log_dir.glob("*.pkl"))
    size_mb = sum(p.stat().st_size for p in paths) / 1e6

    n_base = max(1, int(len(paths) * args.baseline_fraction))
    t0 = time.perf_counter()
    base_scenes = baseline(paths[:n_base])
    base_s = time.perf_counter() - t0
    base_rate = base_scenes / base_s
    t0 = time.perf_counter()
    obj_scenes = baseline_scene_objects(paths[:n_base])
    obj_s = time.perf_counter() - t0
    obj_rate = obj_scenes / obj_s

    split = Split(name="bench", data_split="bench", log_dir=log_dir, scene_filter=SceneFilter(frame_interval=1),
                  source="benchmark")
    t0 = time.perf_counter()
    result = run_extract(split, args.work / "out" / "expert.parquet", ExtractConfig(),
                         executor=ExecutorConfig(kind="process", workers=args.workers))
    ours_s = time.perf_counter() - t0
    ours_rate = result.n_scenes / ours_s

    print(f"logs: {len(paths)} x {FRAMES_PER_LOG} frames ({size_mb:.0f} MB of pickles)")
    print(f"baseline lean (per-scene loop over frame dicts, 1 process): {base_scenes} scenes in {base_s:.1f} s "
          f"= {base_rate:,.0f} scenes/s -> {args.scenes / base_rate:.0f} s for {args.scenes:,} scenes (extrapolated)")
    print(f"baseline scene objects (typed frames per scene, 1 process): {obj_scenes} scenes in {obj_s:.1f} s "
          f"= {obj_rate:,.0f} scenes/s -> {args.scenes / obj_rate:.0f} s for {args.scenes:,} scenes (extrapolated)")
    print(f"cddrive extract ({args.workers} workers, incl. typed parsing, validation, Parquet write): "
          f"{result.n_scenes:,} scenes in {ours_s:.1f} s = {ours_rate:,.0f} scenes/s "
          f"({ours_rate / base_rate:.2f}x lean, {ours_rate / obj_rate:.1f}x scene-objects baseline)")
    target = 300.0
    print(f"target: {args.scenes:,} scenes < {target:.0f} s -> {'PASS' if ours_s < target else 'FAIL'}")


if __name__ == "__main__":
    main()
