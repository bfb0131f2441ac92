"""The `synth` stage: generate a whole synthetic NAVSIM data root, sharded by log.

What it writes under ROOT (NAVSIM's layout, the same formats as real data, read back through the same
readers; shared/spec/navsim-data.md 1.1 and 5.1, nuplan-formats.md 1 and 7):

  ROOT/maps/                                        a NUPLAN_MAPS_ROOT (version JSON + all four cities)
  ROOT/navsim_logs/synth/<log_name>.pkl             OpenScene log pickles (data_split "synth")
  ROOT/sensor_blobs/synth/<log_name>/MergedPointCloud/<token>.pcd   LiDAR sweeps (with --lidar)
  ROOT/splits/train_test_split/synth_{train,test}.yaml (+ scene_filter/...)  split by log (~80/20)
  ROOT/manifest.json                                stage "synth" (written last: the world is complete)
  ROOT/.synth_progress/                             while generating: the config's hash, a mark for the maps and
                                                    a summary row per finished log, so an interrupted run resumes
                                                    (removed at the end)

Camera entries (all 8 CAM_* keys, data_path strings and calibration) are written into the logs, but no
image files are: the synthetic world has no renderer. Every log is a pure function of (seed, log index,
config), so the bytes are the same for any worker count; each file is written atomically and a log's
pickle is written after its sweeps, so an interrupted run never leaves a half-written file, and a rerun
with the same config generates only the logs that are missing.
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

from pipelines.core.atomic import write_json_atomic
from pipelines.core.config import config_hash
from pipelines.core.errors import ConfigError
from pipelines.core.executors import ExecutorConfig, run_tasks
from pipelines.core.failures import FAILURES_NAME, Failure, no_success_error, write_failures
from pipelines.core.manifest import write_manifest
from pipelines.core.progress import NullProgress, Progress
from pipelines.scenes.filters import SceneFilter, write_split
from pipelines.scenes.logs import write_log
from pipelines.scenes.maps import write_map_root
from pipelines.scenes.model import MAP_LOCATIONS, Log
from pipelines.scenes.pcd import write_pcd
from .mapwrite import network_layers
from .roads import NetworkConfig, RoadNetwork, build_network
from .world import BASE_TIME, WorldConfig, build_frames, simulate_log

logger = logging.getLogger(__name__)

STAGE = "synth"
DATA_SPLIT = "synth"
PROGRESS_DIR = ".synth_progress"
_PROGRESS_CONFIG = "config.json"
_MAPS_DONE = "maps.done.json"


@dataclass(frozen=True)
class SynthConfig:
    """The synthetic world: sizes, seed and the world's parameters.

    logs: number of logs; frames_per_log: 2 Hz frames per log (>= 14 for one NAVSIM scene);
    maps: how many of the four cities the logs are spread over (all four maps are always written);
    seed: the world seed; lidar: write LiDAR sweeps; test_fraction: share of logs in synth_test.
    """

    logs: int = 20
    frames_per_log: int = 40
    maps: int = 4
    seed: int = 0
    lidar: bool = True
    test_fraction: float = 0.2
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

    def world_config(self) -> WorldConfig:
        return dataclasses.replace(self.world, frames_per_log=self.frames_per_log, lidar=self.lidar,
                                   network=self.network)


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
    n_points = 0
    if cfg.lidar:
        for fr, pts in zip(frames, sweeps):
            write_pcd(sensor_root / fr.lidar_path, pts)
            n_points += int(pts.shape[1])
    write_log(root / "navsim_logs" / DATA_SPLIT / f"{name}.pkl", Log(name=name, frames=tuple(frames)))
    cmd = np.stack([f.driving_command for f in frames]).sum(axis=0)
    return {"log_name": name, "map_location": location, "frames": len(frames), "points": n_points,
            "commands": cmd.tolist(), "maneuvers": sorted(set(sim.maneuvers) - {""}),
            "distance_m": float(np.sum(np.hypot(*np.diff(sim.ego[:, :2], axis=0).T)))}


def _clear_outputs(root: Path) -> None:
    for p in (root / "navsim_logs" / DATA_SPLIT, root / "sensor_blobs" / DATA_SPLIT, root / "maps",
              root / PROGRESS_DIR):
        if p.exists():
            shutil.rmtree(p)
    tts = root / "splits" / "train_test_split"
    for name in ("synth_train", "synth_test"):
        for p in (tts / f"{name}.yaml", tts / "scene_filter" / f"{name}.yaml"):
            if p.exists():
                p.unlink()
    for p in (root / "manifest.json", root / FAILURES_NAME):
        if p.exists():
            p.unlink()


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
    for name, logs in (("synth_train", train), ("synth_test", test)):
        write_split(splits_dir, name, DATA_SPLIT,
                    SceneFilter(num_history_frames=4, num_future_frames=10, frame_interval=1, has_route=True,
                                log_names=tuple(logs)))
    if failures:
        write_failures(root / FAILURES_NAME, failures)
    commands = np.sum([r["commands"] for r in rows], axis=0).tolist() if rows else [0, 0, 0, 0]
    counts = {"logs": len(rows), "frames": int(sum(r["frames"] for r in rows)),
              "points": int(sum(r["points"] for r in rows)), "train_logs": len(train), "test_logs": len(test),
              "failed": len(failures), "commands_left_straight_right_unknown": commands}
    write_manifest(root, STAGE, config, inputs={}, dims={"data_split": DATA_SPLIT, "frame_interval_s": 0.5,
                                                          "frames_per_log": config.frames_per_log,
                                                          "lidar": config.lidar, "camera_images": False},
                   counts=counts)
    shutil.rmtree(root / PROGRESS_DIR, ignore_errors=True)
    return {"root": str(root), "maps_root": str(root / "maps"), "log_dir": str(root / "navsim_logs" / DATA_SPLIT),
            "sensor_dir": str(root / "sensor_blobs" / DATA_SPLIT), "splits_dir": str(splits_dir),
            "counts": counts, "logs": rows, "failures": failures, "resumed_logs": len(done),
            "note": "camera data_path strings are written for all 8 cameras; image files are not"}
