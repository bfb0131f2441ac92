"""The `synth` stage: generate a whole synthetic NAVSIM data root, sharded by log.

What it writes under ROOT (NAVSIM's layout, the same formats as real data, read back through the same
readers; shared/spec/navsim-data.md 1.1 and 5.1, nuplan-formats.md 1 and 7):

  ROOT/maps/                                        a NUPLAN_MAPS_ROOT (version JSON + all four cities)
  ROOT/navsim_logs/synth/<log_name>.pkl             OpenScene log pickles (data_split "synth")
  ROOT/sensor_blobs/synth/<log_name>/MergedPointCloud/<token>.pcd   LiDAR sweeps (with --lidar)
  ROOT/sensor_blobs/synth/<log_name>/CAM_*/<token>.jpg             camera images (--cameras front|all)
  ROOT/splits/train_test_split/synth_{train,test}.yaml (+ scene_filter/...)  split by log (~80/20), all windows
  ROOT/splits/train_test_split/synth_nav{train,test}.yaml     NAVSIM-style challenging scenes (navsplits.py)
  ROOT/splits/nav_scene_scores.parquet              the constant-velocity and expert PDMS of every window
  ROOT/situations.csv, ROOT/scene_situations.parquet  the behaviour mix: share of scenes per situation
  ROOT/manifest.json                                stage "synth" (written last: the world is complete)
  ROOT/.synth_progress/                             while generating: the config's hash, a mark for the maps and
                                                    a summary row per finished log, so an interrupted run resumes
                                                    (removed at the end)

Every frame lists all 8 CAM_* entries (data_path and calibration); images are rendered (`camera.py`) for
the cameras chosen: none, front (CAM_L0, CAM_F0, CAM_R0; the default) or all 8. Every log is a pure
function of (seed, log index, config), so the bytes are the same for any worker count; each file is
written atomically and a log's pickle is written after its sensor blobs, so an interrupted run never leaves
a half-written file, and a rerun with the same config generates only the logs that are missing. Sensor
blobs are renamed into place without an fsync each (the cost of hundreds of small flushes per log): an
interrupted process loses nothing, but after an operating-system crash regenerate with --overwrite.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from contextlib import closing
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipelines.core.atomic import atomic_path, write_json_atomic, write_text_atomic
from pipelines.core.config import config_hash
from pipelines.core.errors import ConfigError
from pipelines.core.executors import ExecutorConfig, run_tasks
from pipelines.core.failures import FAILURES_NAME, Failure, no_success_error, write_failures
from pipelines.core.manifest import write_manifest
from pipelines.core.progress import NullProgress, Progress
from pipelines.scenes.filters import write_split
from pipelines.scenes.logs import write_log
from pipelines.scenes.images import write_jpeg
from pipelines.scenes.maps import write_map_root
from pipelines.scenes.model import MAP_LOCATIONS, Log
from pipelines.scenes.pcd import write_pcd
from .behaviour import SITUATIONS, scene_situations, situation_shares
from .camera import camera_names, image_memory_reuse
from .mapwrite import network_layers
from .navsplits import SCORES_NAME, WINDOWS, NavFilterTask, nav_filter, score_log, write_scores
from .roads import NetworkConfig, RoadNetwork, build_network
from .world import BASE_TIME, WorldConfig, build_frames, camera_images, simulate_log

logger = logging.getLogger(__name__)

STAGE = "synth"
DATA_SPLIT = "synth"
SPLIT_NAMES = ("synth_train", "synth_test", "synth_fit", "synth_val", "synth_navtrain", "synth_navtest")
SITUATIONS_CSV = "situations.csv"
SITUATIONS_PARQUET = "scene_situations.parquet"
PROGRESS_DIR = ".synth_progress"
_PROGRESS_CONFIG = "config.json"
_MAPS_DONE = "maps.done.json"
CAMERA_FRAMES = ("history", "all")


@dataclass(frozen=True)
class SynthConfig:
    """The synthetic world: sizes, seed and the world's parameters.

    logs: number of logs; frames_per_log: 2 Hz frames per log (>= 14 for one NAVSIM scene);
    maps: how many of the four cities the logs are spread over (all four maps are always written);
    seed: the world seed; lidar: write LiDAR sweeps; cameras: which camera images to render (none,
    front = CAM_L0/F0/R0, all = the 8); test_fraction: share of logs in synth_test; val_fraction: share of
    the synth_train logs that also form synth_val, the validation split for choices tuned on a world, with
    synth_fit = synth_train without them (what such a run trains on; 0 writes neither); nav_splits: also
    select synth_navtrain / synth_navtest the way NAVSIM selected navtrain / navtest (v1 PDMS of every
    window, about 0.1 s per window); camera_frames: "history" renders the images of the frames that are a
    history frame of some scene window (4 history + 10 future frames: all but a log's last 10, which are only
    ever future frames and which NAVSIM never reads sensors of; like NAVSIM's navtrain sensor download, which
    holds only the frames navtrain needs), "all" of every frame. Every frame lists its `cams` either way.
    """

    logs: int = 20
    frames_per_log: int = 40
    maps: int = 4
    seed: int = 0
    lidar: bool = True
    cameras: str = "front"
    test_fraction: float = 0.2
    val_fraction: float = 0.0
    nav_splits: bool = True
    camera_frames: str = "history"
    network: NetworkConfig = field(default_factory=NetworkConfig)
    world: WorldConfig = field(default_factory=WorldConfig)

    def __post_init__(self) -> None:
        if self.logs < 1:
            raise ConfigError(f"logs = {self.logs}", expected=">= 1")
        if self.frames_per_log < 1:
            raise ConfigError(f"frames_per_log = {self.frames_per_log}",
                              expected=">= 1 (>= 14 for a NAVSIM scene of 4 history + 10 future frames)")
        if not 1 <= self.maps <= len(MAP_LOCATIONS):
            raise ConfigError(f"maps = {self.maps}", expected=f"1..{len(MAP_LOCATIONS)} (the nuPlan cities)")
        if not 0.0 <= self.test_fraction < 1.0:
            raise ConfigError(f"test_fraction = {self.test_fraction}", expected="in [0, 1)")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"val_fraction = {self.val_fraction}", expected="in [0, 1) (a share of synth_train)")
        camera_names(self.cameras)
        if self.camera_frames not in CAMERA_FRAMES:
            raise ConfigError(f"camera_frames = {self.camera_frames!r}", expected=f"one of {CAMERA_FRAMES}",
                              fix='"history" (the frames a scene reads sensors of) or "all"')

    def camera_frame_count(self) -> int:
        """How many of a log's first frames get images (the rest are only ever future frames)."""
        if self.camera_frames == "all":
            return self.frames_per_log
        return max(0, self.frames_per_log - WINDOWS.num_future_frames)

    def world_config(self) -> WorldConfig:
        return dataclasses.replace(self.world, frames_per_log=self.frames_per_log, lidar=self.lidar,
                                   cameras=camera_names(self.cameras), network=self.network)


def log_name(log_index: int, frames_per_log: int) -> str:
    """A real-looking OpenScene log name, e.g. 2026.01.01.00.00.00_synth-000_00000_00039."""
    import datetime as _dt
    stamp = (BASE_TIME + _dt.timedelta(hours=log_index)).strftime("%Y.%m.%d.%H.%M.%S")
    return f"{stamp}_synth-{log_index % 1000:03d}_{0:05d}_{frames_per_log - 1:05d}"


def city_of(log_index: int, maps: int) -> str:
    return MAP_LOCATIONS[log_index % maps]


@lru_cache(maxsize=8)
def network_for(location: str, seed: int, config: NetworkConfig) -> RoadNetwork:
    """The network of one city (cached once per process; a pure function of seed and config)."""
    return build_network(location, config, np.random.default_rng([seed, MAP_LOCATIONS.index(location), 99]))


@dataclass(frozen=True)
class LogTask:
    log_index: int
    root: str
    config: SynthConfig


def generate_log(task: LogTask) -> dict[str, Any]:
    """Simulate and write one log (sweeps first, then the pickle); returns its summary row."""
    cfg = task.config
    root = Path(task.root)
    name = log_name(task.log_index, cfg.frames_per_log)
    location = city_of(task.log_index, cfg.maps)
    net = network_for(location, cfg.seed, cfg.network)
    wcfg = cfg.world_config()
    sim = simulate_log(net, wcfg, np.random.default_rng([cfg.seed, task.log_index]))
    frames, sweeps = build_frames(net, sim, wcfg, log_name=name, log_index=task.log_index, seed=cfg.seed,
                                  vehicle_name=f"synth-{task.log_index % 1000:03d}")
    sensor_root = root / "sensor_blobs" / DATA_SPLIT
    n_points = n_images = 0
    if cfg.lidar:
        for fr, pts in zip(frames, sweeps):
            write_pcd(sensor_root / fr.lidar_path, pts, fsync=False)
            n_points += int(pts.shape[1])
    # a frame's images and the next frame's are alive at once while the generator renders the next
    with image_memory_reuse(2 * len(wcfg.cameras) + 1):
        for path, image in camera_images(net, sim, frames[:cfg.camera_frame_count()], wcfg):
            write_jpeg(sensor_root / path, image, wcfg.camera.jpeg_quality, fsync=False)
            n_images += 1
    write_log(root / "navsim_logs" / DATA_SPLIT / f"{name}.pkl", Log(name=name, frames=tuple(frames)))
    cmd = np.stack([f.driving_command for f in frames]).sum(axis=0)
    turns = [net.lanes[int(f)].turn if net.lanes[int(f)].kind == "connector" else "" for f in sim.ego_lane]
    scenes = scene_situations(sim.ego, turns, sim.maneuvers, sim.reasons, sim.frame_steps,
                              num_history=WINDOWS.num_history_frames, num_future=WINDOWS.num_future_frames)
    return {"log_name": name, "map_location": location, "frames": len(frames), "points": n_points,
            "images": n_images,
            "commands": cmd.tolist(), "maneuvers": sorted(set(sim.maneuvers) - {""}),
            "distance_m": float(np.sum(np.hypot(*np.diff(sim.ego[:, :2], axis=0).T))),
            "scene_situations": [(frames[f].token, sorted(labels)) for f, labels in scenes]}


def _clear_outputs(root: Path) -> None:
    for p in (root / "navsim_logs" / DATA_SPLIT, root / "sensor_blobs" / DATA_SPLIT, root / "maps",
              root / PROGRESS_DIR):
        if p.exists():
            shutil.rmtree(p)
    tts = root / "splits" / "train_test_split"
    for name in SPLIT_NAMES:
        for p in (tts / f"{name}.yaml", tts / "scene_filter" / f"{name}.yaml"):
            if p.exists():
                p.unlink()
    for p in (root / "manifest.json", root / FAILURES_NAME, root / "splits" / SCORES_NAME, root / SITUATIONS_CSV,
              root / SITUATIONS_PARQUET):
        if p.exists():
            p.unlink()


def _nav_splits(root: Path, logs: list[str], train: list[str], test: list[str], executor: ExecutorConfig,
                progress: Progress, failures: list[Failure], fail_fast: bool) -> dict[str, int]:
    """Score every window of every log (navsplits.score_log, sharded by log) and write synth_navtrain /
    synth_navtest and the scores file; returns the scene counts."""
    log_dir = root / "navsim_logs" / DATA_SPLIT
    tasks = [NavFilterTask(str(log_dir / f"{name}.pkl"), str(root / "maps")) for name in logs]
    per_log: dict[str, list[dict[str, Any]]] = {}
    progress.start(len(tasks), "nav splits")
    for task, outcome in run_tasks(score_log, tasks, executor):
        if isinstance(outcome, Exception):
            failures.append(Failure.from_exception(STAGE, Path(task.log_path).stem, outcome))
            logger.error("nav-split scoring of %s failed: %s", task.log_path, outcome)
            if fail_fast:
                break
        else:
            per_log[Path(task.log_path).stem] = outcome
        progress.advance()
    progress.stop()
    scores = [r for name in sorted(per_log) for r in per_log[name]]
    write_scores(root / "splits" / SCORES_NAME, scores)
    counts = {}
    for name, split_logs_ in (("synth_navtrain", train), ("synth_navtest", test)):
        filt = nav_filter(split_logs_, scores)
        write_split(root / "splits", name, DATA_SPLIT, filt)
        counts[f"{name}_scenes"] = len(filt.tokens)
    return counts


def _write_situations(root: Path, rows: list[dict[str, Any]], shares: dict[str, float]) -> None:
    """situations.csv (situation, scenes, share) and scene_situations.parquet (token, log_name, situations)."""
    n = sum(len(r["scene_situations"]) for r in rows)
    lines = ["situation,scenes,share"] + [f"{s},{round(shares[s] * n)},{shares[s]:.4f}" for s in SITUATIONS]
    write_text_atomic(root / SITUATIONS_CSV, "\n".join(lines) + "\n")
    table = pa.table({
        "token": pa.array([tok for r in rows for tok, _ in r["scene_situations"]], pa.string()),
        "log_name": pa.array([r["log_name"] for r in rows for _ in r["scene_situations"]], pa.string()),
        "situations": pa.array([labels for r in rows for _, labels in r["scene_situations"]], pa.list_(pa.string()))})
    with atomic_path(root / SITUATIONS_PARQUET) as tmp:
        pq.write_table(table, tmp)


def split_logs(names: list[str], test_fraction: float) -> tuple[list[str], list[str]]:
    """Deterministic split by log: every k-th log (sorted by name) goes to test."""
    names = sorted(names)
    if len(names) < 2 or test_fraction <= 0:
        return names, []
    n_test = max(1, int(round(test_fraction * len(names))))
    step = len(names) / n_test
    test_idx = {min(len(names) - 1, int((i + 1) * step) - 1) for i in range(n_test)}
    return [n for i, n in enumerate(names) if i not in test_idx], [n for i, n in enumerate(names) if i in test_idx]


def _finished_logs(root: Path, config: SynthConfig) -> dict[str, dict[str, Any]] | None:
    """The summary rows of the logs an interrupted run of the same config finished (None: nothing to resume)."""
    progress_dir = root / PROGRESS_DIR
    try:
        marker = json.loads((progress_dir / _PROGRESS_CONFIG).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None
    if marker.get("config_hash") != config_hash(config) or (root / "manifest.json").exists():
        return None
    rows = {}
    for path in progress_dir.glob("*.json"):
        if path.name in (_PROGRESS_CONFIG, _MAPS_DONE):
            continue
        try:
            row = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            continue  # redone
        if (root / "navsim_logs" / DATA_SPLIT / f"{row.get('log_name')}.pkl").is_file():
            rows[row["log_name"]] = row
    return rows


def generate_world(config: SynthConfig, root: str | Path, executor: ExecutorConfig = ExecutorConfig(),
                   progress: Progress = NullProgress(), *, overwrite: bool = False, resume: bool = True,
                   fail_fast: bool = False) -> dict[str, Any]:
    """Generate the synthetic world under `root`.

    Args:
        config: sizes, seed and world parameters.
        root: the output data root (becomes OPENSCENE_DATA_ROOT; maps under root/maps).
        executor: how logs are sharded over workers.
        progress: progress reporter (one tick per log).
        overwrite: replace an existing synthetic world under root (only its own outputs are removed).
        resume: when root holds an unfinished world of the same config (an interrupted run), keep its
            finished logs and generate the rest (whatever `overwrite` says).
        fail_fast: stop at the first failed log.
    Returns:
        A summary: counts, paths, per-log rows, failures, and how many logs were resumed.
    Raises:
        ConfigError: root already holds a synthetic world (complete, or unfinished with another config) and
        overwrite is False. The first failure's error when every log failed.
    """
    root = Path(root)
    done = _finished_logs(root, config) if resume else None
    if done is None:
        if any(p.exists() for p in (root / "manifest.json", root / "navsim_logs" / DATA_SPLIT, root / PROGRESS_DIR)):
            if not overwrite:
                state = ("" if (root / "manifest.json").exists()
                         else " (unfinished, made with another config)" if resume else " (unfinished)")
                raise ConfigError(f"{root} already holds a synthetic world{state}",
                                  fix="pass --overwrite to replace it, or choose another --out")
            _clear_outputs(root)
        done = {}
        write_json_atomic(root / PROGRESS_DIR / _PROGRESS_CONFIG, {"config_hash": config_hash(config)})
    else:
        logger.info("resuming the unfinished world in %s: %d of %d logs are done", root, len(done), config.logs)
    root.mkdir(parents=True, exist_ok=True)
    maps_done = root / PROGRESS_DIR / _MAPS_DONE
    if not maps_done.is_file():  # maps: all four cities, each a pure function of (seed, city)
        progress.start(len(MAP_LOCATIONS), "maps", unit="maps")
        layers = {}
        for loc in MAP_LOCATIONS:
            layers[loc] = network_layers(network_for(loc, config.seed, config.network))
            progress.advance()
        write_map_root(root / "maps", layers)
        progress.stop()
        write_json_atomic(maps_done, {"maps": list(MAP_LOCATIONS)})
    tasks = [LogTask(i, str(root), config) for i in range(config.logs)
             if log_name(i, config.frames_per_log) not in done]
    rows, failures = list(done.values()), []
    progress.start(len(tasks), "logs", unit="logs")
    try:
        with closing(run_tasks(generate_log, tasks, executor)) as results:
            for task, outcome in results:
                if isinstance(outcome, Exception):
                    failures.append(Failure.from_exception(STAGE, log_name(task.log_index, config.frames_per_log),
                                                           outcome))
                    logger.error("log %d failed: %s", task.log_index, outcome)
                    if fail_fast:
                        break
                else:
                    rows.append(outcome)
                    write_json_atomic(root / PROGRESS_DIR / f"{outcome['log_name']}.json", outcome)
                progress.advance()
    finally:
        progress.stop()
    if not rows and failures:
        write_failures(root / FAILURES_NAME, failures)
        raise no_success_error(failures, "log", root / FAILURES_NAME)
    rows.sort(key=lambda r: r["log_name"])
    train, test = split_logs([r["log_name"] for r in rows], config.test_fraction)
    splits_dir = root / "splits"
    named = [("synth_train", train), ("synth_test", test)]
    fit, val = split_logs(train, config.val_fraction)
    if val:
        named += [("synth_fit", fit), ("synth_val", val)]
    for name, logs in named:
        write_split(splits_dir, name, DATA_SPLIT, WINDOWS.replace(log_names=tuple(logs)))
    nav = {}
    if config.nav_splits and rows:
        nav = _nav_splits(root, [r["log_name"] for r in rows], train, test, executor, progress, failures, fail_fast)
    per_scene = [set(labels) for r in rows for _, labels in r["scene_situations"]]
    shares = situation_shares(per_scene)
    _write_situations(root, rows, shares)
    if failures:
        write_failures(root / FAILURES_NAME, failures)
    commands = np.sum([r["commands"] for r in rows], axis=0).tolist() if rows else [0, 0, 0, 0]
    counts = {"logs": len(rows), "frames": int(sum(r["frames"] for r in rows)),
              "points": int(sum(r["points"] for r in rows)), "images": int(sum(r["images"] for r in rows)),
              "train_logs": len(train), "test_logs": len(test), "val_logs": len(val), "scenes": len(per_scene), **nav,
              "failed": len(failures), "commands_left_straight_right_unknown": commands,
              "situation_shares": shares}
    write_manifest(root, STAGE, config, inputs={}, dims={"data_split": DATA_SPLIT, "frame_interval_s": 0.5,
                                                          "frames_per_log": config.frames_per_log,
                                                          "lidar": config.lidar,
                                                          "camera_images": list(camera_names(config.cameras))},
                   counts=counts)
    shutil.rmtree(root / PROGRESS_DIR, ignore_errors=True)
    return {"root": str(root), "maps_root": str(root / "maps"), "log_dir": str(root / "navsim_logs" / DATA_SPLIT),
            "sensor_dir": str(root / "sensor_blobs" / DATA_SPLIT), "splits_dir": str(splits_dir),
            "counts": counts, "logs": rows, "failures": failures, "resumed_logs": len(done),
            "note": f"camera images: {', '.join(camera_names(config.cameras)) or 'none'} "
                    "(every frame lists all 8 camera entries)"}
