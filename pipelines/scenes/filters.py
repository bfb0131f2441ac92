"""NAVSIM scene filters and splits: windows over logs, as NAVSIM's SceneLoader cuts them.

Reproduces `navsim/common/dataloader.py::filter_scenes` and `SceneFilter` (main @ 0a380a9; v1.1 has
the first seven fields): windows of `num_history_frames + num_future_frames` frames start every
`frame_interval` frames (default: the window length, i.e. non-overlapping); short tail windows are
dropped; `has_route` drops windows whose current frame has no `roadblock_ids`; `tokens` keeps listed
current-frame tokens; `max_scenes` stops after that many scenes. Logs are visited in sorted file-name
order (NAVSIM uses directory order, which is arbitrary), so `max_scenes` is deterministic here.

Split YAMLs use NAVSIM's layout so that users' `navtrain.yaml` / `navtest.yaml` work unchanged:
  <splits>/train_test_split/<name>.yaml               (defaults: [scene_filter: <name>], data_split: <folder>)
  <splits>/train_test_split/scene_filter/<name>.yaml  (_target_: navsim.common.dataclasses.SceneFilter, ...)
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence, TypeVar

import yaml

from pipelines.core.atomic import write_text_atomic
from pipelines.core.errors import ConfigError, DataFormatError, MissingDataError
from .model import Log, SceneWindow

T = TypeVar("T")
SCENE_FILTER_TARGET = "navsim.common.dataclasses.SceneFilter"
#: Built-in splits: every scene of a data folder with the default (non-overlapping) filter, as NAVSIM's
#: `mini`, `trainval`, `test` splits use `all_scenes.yaml`.
BUILTIN_ALL_SCENES = ("mini", "trainval", "test", "private_test_hard")


@dataclass(frozen=True)
class SceneFilter:
    """NAVSIM's SceneFilter (v2 fields; v1.1 files hold only the first seven)."""

    num_history_frames: int = 4
    num_future_frames: int = 10
    frame_interval: int | None = None
    has_route: bool = True
    max_scenes: int | None = None
    log_names: tuple[str, ...] | None = None
    tokens: tuple[str, ...] | None = None
    include_synthetic_scenes: bool = False
    all_mapping: tuple[Any, ...] | None = None
    synthetic_scene_tokens: tuple[str, ...] | None = None
    reactive_synthetic_initial_tokens: tuple[str, ...] | None = None
    non_reactive_synthetic_initial_tokens: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if self.num_history_frames < 1:
            raise ConfigError(f"num_history_frames = {self.num_history_frames}", expected=">= 1")
        if self.num_future_frames < 0:
            raise ConfigError(f"num_future_frames = {self.num_future_frames}", expected=">= 0")
        if self.frame_interval is not None and self.frame_interval < 1:
            raise ConfigError(f"frame_interval = {self.frame_interval}", expected="None or >= 1")
        if self.max_scenes is not None and self.max_scenes < 1:
            raise ConfigError(f"max_scenes = {self.max_scenes}", expected="None or >= 1")

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames

    @property
    def interval(self) -> int:
        return self.frame_interval if self.frame_interval is not None else self.num_frames

    def replace(self, **changes: Any) -> "SceneFilter":
        return dataclasses.replace(self, **changes)

    # ------------------------------------------------------------------ YAML
    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<dict>") -> "SceneFilter":
        fields = {f.name for f in dataclasses.fields(cls)}
        values: dict[str, Any] = {}
        for key, value in data.items():
            if key.startswith("_") or key == "defaults":
                continue
            if key not in fields:
                raise DataFormatError(f"scene filter {source} has unknown key {key!r}",
                                      expected=f"keys of NAVSIM's SceneFilter: {sorted(fields)}")
            if isinstance(value, list):
                value = tuple(tuple(v) if isinstance(v, list) else v for v in value) \
                    if key == "all_mapping" else tuple(str(v) for v in value)
            values[key] = value
        return cls(**values)

    @classmethod
    def from_yaml(cls, path: str | Path) -> "SceneFilter":
        """Read a NAVSIM scene-filter YAML (hydra `_target_`/`_convert_` keys are accepted and ignored)."""
        path = Path(path)
        data = _read_yaml(path)
        return cls.from_dict(data, str(path))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"_target_": SCENE_FILTER_TARGET, "_convert_": "all"}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, tuple):
                value = [list(v) if isinstance(v, tuple) else v for v in value]
            out[f.name] = value
        return out

    def to_yaml(self, path: str | Path) -> Path:
        return write_text_atomic(path, yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=False))


def _read_yaml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise MissingDataError(f"YAML file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as exc:
        raise DataFormatError(f"{path} is not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise DataFormatError(f"{path} holds a {type(data).__name__}", expected="a mapping")
    return data


def scene_windows(log: Log, scene_filter: SceneFilter) -> list[SceneWindow]:
    """The scenes of one log that pass the filter (NAVSIM's windowing; `max_scenes` not applied here)."""
    n, interval = scene_filter.num_frames, scene_filter.interval
    h = scene_filter.num_history_frames
    wanted = set(scene_filter.tokens) if scene_filter.tokens is not None else None
    out = []
    for start in range(0, len(log.frames), interval):
        if start + n > len(log.frames):
            continue
        current = log.frames[start + h - 1]
        if scene_filter.has_route and len(current.roadblock_ids) == 0:
            continue
        if wanted is not None and current.token not in wanted:
            continue
        out.append(SceneWindow(log, start, h, scene_filter.num_future_frames))
    return out


def log_windows(log: Log, scene_filter: SceneFilter, tokens: Sequence[str] | None = None) -> list[SceneWindow]:
    """`scene_windows` of one log, restricted to `tokens` when given (e.g. a log's share of `max_scene_tokens`)."""
    windows = scene_windows(log, scene_filter)
    if tokens is not None:
        keep = set(tokens)
        windows = [w for w in windows if w.token in keep]
    return windows


def max_scene_tokens(paths: Sequence[Path], scene_filter: SceneFilter) -> dict[str, tuple[str, ...]]:
    """Per log file (str path), the tokens kept under the filter's `max_scenes` (logs in the given order; logs
    past the limit are not read and keep no token)."""
    from .logs import read_log
    out: dict[str, tuple[str, ...]] = {str(p): () for p in paths}
    windows = (scene_windows(read_log(p), scene_filter) for p in paths)
    for p, kept in zip(paths, limit_scenes(windows, scene_filter)):
        out[str(p)] = tuple(w.token for w in kept)
    return out


def limit_scenes(scenes_per_log: Iterable[Sequence[T]], scene_filter: SceneFilter) -> Iterator[Sequence[T]]:
    """Apply `max_scenes` across logs, in the order given, as NAVSIM's loader stops loading.

    Args:
        scenes_per_log: per log, its scenes in order (windows, token lists, row indices: anything sliceable);
            consumed lazily, so logs after the limit are never produced (e.g. never read).
    Yields:
        Per log, the scenes kept; stops after the log that reaches the limit.
    """
    remaining = scene_filter.max_scenes
    for scenes in scenes_per_log:
        if remaining is not None:
            scenes = scenes[:remaining]
            remaining -= len(scenes)
        yield scenes
        if remaining is not None and remaining <= 0:
            return


@dataclass(frozen=True)
class Split:
    """A resolved split: where its logs are and which scenes it selects."""

    name: str
    data_split: str
    log_dir: Path
    scene_filter: SceneFilter
    source: str


def write_split(splits_dir: str | Path, name: str, data_split: str, scene_filter: SceneFilter) -> Path:
    """Write a split in NAVSIM's layout; returns the train_test_split YAML path."""
    splits_dir = Path(splits_dir)
    scene_filter.to_yaml(splits_dir / "train_test_split" / "scene_filter" / f"{name}.yaml")
    body = {"defaults": [{"scene_filter": name}], "data_split": data_split}
    return write_text_atomic(splits_dir / "train_test_split" / f"{name}.yaml",
                             yaml.safe_dump(body, sort_keys=False))


def available_splits(splits_dir: str | Path | None) -> list[str]:
    if splits_dir is None or not (Path(splits_dir) / "train_test_split").is_dir():
        return list(BUILTIN_ALL_SCENES)
    names = sorted(p.stem for p in (Path(splits_dir) / "train_test_split").glob("*.yaml"))
    return names + [b for b in BUILTIN_ALL_SCENES if b not in names]


def resolve_split(split: str | None, data_root: str | Path, splits_dir: str | Path | None = None, *,
                  scene_filter_path: str | Path | None = None, data_split: str | None = None) -> Split:
    """Resolve a split name (or a scene-filter YAML) to its log folder and filter.

    The split's name (provenance in every manifest) is the split's, or, when a scene filter is given, the
    filter's file stem (`navtrain` for `--scene-filter navtrain.yaml`), joined to the split's as
    `<split>+<filter>` when both are given; `source` is the file the filter came from.

    Args:
        split: a split name found in `<splits_dir>/train_test_split/<split>.yaml` (NAVSIM layout; the
            default `splits_dir` is `<data_root>/splits`), a built-in all-scenes split (`mini`,
            `trainval`, `test`, `private_test_hard`), or a path to a train_test_split or scene_filter YAML;
            None when `scene_filter_path` and `data_split` say everything.
        data_root: the OpenScene data root (holds `navsim_logs/<data_split>/`).
        splits_dir: where split YAMLs live.
        scene_filter_path: an explicit scene-filter YAML (overrides the split's own filter).
        data_split: explicit log folder name under navsim_logs/ (overrides the split's data_split).
    Raises:
        ConfigError: unknown split (the message lists the available ones).
    """
    data_root = Path(data_root)
    splits_dir = Path(splits_dir) if splits_dir is not None else data_root / "splits"
    tts_dir = splits_dir / "train_test_split"
    if split is None:
        if scene_filter_path is None:
            raise ConfigError("no split given", expected=f"--split (one of {available_splits(splits_dir)}, or a "
                                                          "YAML path), or --scene-filter FILE with --data-split FOLDER")
        if data_split is None:
            raise ConfigError(f"--scene-filter {scene_filter_path} without --split names no log folder",
                              fix="pass --data-split <folder under navsim_logs/> (trainval for navtrain, "
                                  "test for navtest)")
        scene_filter = SceneFilter.from_yaml(scene_filter_path)
        return Split(name=Path(scene_filter_path).stem, data_split=data_split,
                     log_dir=data_root / "navsim_logs" / data_split, scene_filter=scene_filter,
                     source=str(scene_filter_path))
    candidate = Path(split)
    yaml_path: Path | None = None
    if candidate.suffix in (".yaml", ".yml") and candidate.is_file():
        yaml_path = candidate
    elif (tts_dir / f"{split}.yaml").is_file():
        yaml_path = tts_dir / f"{split}.yaml"

    scene_filter: SceneFilter | None = None
    split_data: str | None = None
    source = "built-in"
    if yaml_path is not None:
        data = _read_yaml(yaml_path)
        source = str(yaml_path)
        if "data_split" in data or "defaults" in data:  # a train_test_split YAML
            split_data = data.get("data_split")
            filter_name = None
            for entry in data.get("defaults", []) or []:
                if isinstance(entry, dict) and "scene_filter" in entry:
                    filter_name = entry["scene_filter"]
            if filter_name is not None:
                filter_file = yaml_path.parent / "scene_filter" / f"{filter_name}.yaml"
                if not filter_file.is_file():
                    raise MissingDataError(f"split {split!r} names scene filter {filter_name!r}",
                                           expected=f"a file {filter_file}",
                                           fix="copy the scene_filter YAML next to the split YAML")
                scene_filter = SceneFilter.from_yaml(filter_file)
        else:  # a bare scene_filter YAML
            scene_filter = SceneFilter.from_dict(data, source)
    elif split in BUILTIN_ALL_SCENES:
        split_data, scene_filter = split, SceneFilter()
    elif scene_filter_path is None:
        raise ConfigError(f"unknown split {split!r}",
                          expected=f"one of {available_splits(splits_dir)} (from {tts_dir}) or a YAML path",
                          fix="pass --splits-dir to the folder holding train_test_split/, or --scene-filter FILE")
    if scene_filter_path is not None:
        scene_filter = SceneFilter.from_yaml(scene_filter_path)
        source = str(scene_filter_path)
    if data_split is not None:
        split_data = data_split
    if split_data is None:
        raise ConfigError(f"split {split!r} does not say which log folder it reads (no data_split)",
                          fix="pass --data-split <folder under navsim_logs/>")
    log_dir = data_root / "navsim_logs" / split_data
    name = Path(split).stem if yaml_path is not None and split == str(yaml_path) else split
    if scene_filter_path is not None:
        name = f"{name}+{Path(scene_filter_path).stem}"
    return Split(name=name, data_split=split_data, log_dir=log_dir,
                 scene_filter=scene_filter or SceneFilter(), source=source)
