"""Read and write OpenScene / NAVSIM log pickles (`navsim_logs/<split>/<log_name>.pkl`).

A log file is a plain pickle of a list of frame dicts at 2 Hz, with the keys of OpenScene's converter
(shared/spec/navsim-data.md 1.2, nuplan-formats.md 7). `read_log` turns it into a typed
`pipelines.scenes.model.Log`; `write_log` writes every key of the published format back, so that
NAVSIM's SceneLoader and metric caching accept what we write, and `read_log(write_log(log))`
reproduces the log.

Real logs were pickled with numpy 1.x (module paths `numpy.core.*`); the reader maps those to numpy 2's
`numpy._core` so they load without warnings on either numpy.
"""
from __future__ import annotations

import io
import logging
import pickle
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from pipelines.core.atomic import atomic_path
from pipelines.core.errors import DataFormatError, EmptySelectionError, MissingDataError
from .model import CAMERA_NAMES, KNOWN_NAMES, MAP_LOCATIONS, Annotations, Camera, Frame, Log

logger = logging.getLogger(__name__)

#: Keys every frame must have for NAVSIM to load it (navsim-data.md 1.2 "R" column; `anns` may be absent
#: only in the private test split).
REQUIRED_KEYS = ("token", "timestamp", "log_name", "map_location", "scene_token", "roadblock_ids",
                 "traffic_lights", "ego2global_translation", "ego2global_rotation", "ego_dynamic_state",
                 "driving_command", "cams", "lidar_path")
#: Keys the typed model owns; anything else is kept in `Frame.extra`.
_MODEL_KEYS = set(REQUIRED_KEYS) | {
    "anns", "frame_idx", "log_token", "scene_name", "vehicle_name", "can_bus", "lidar2ego_translation",
    "lidar2ego_rotation", "sample_prev", "sample_next", "ego2global", "lidar2ego", "lidar2global"}
_NUMPY2 = int(np.__version__.split(".")[0]) >= 2
_LOG_MAP_ALIASES = {"las_vegas": "us-nv-las-vegas-strip"}


class _CompatUnpickler(pickle.Unpickler):
    """Unpickler that maps numpy 1.x module paths to numpy 2 (and refuses nothing else)."""

    def find_class(self, module: str, name: str) -> Any:
        if _NUMPY2 and (module == "numpy.core" or module.startswith("numpy.core.")):
            module = "numpy._core" + module[len("numpy.core"):]
        return super().find_class(module, name)


class _CountingUnpickler(pickle._Unpickler):  # type: ignore[name-defined]
    """Pure-Python unpickler used only after a failure, to tell at which frame the file broke."""

    def find_class(self, module: str, name: str) -> Any:
        if _NUMPY2 and (module == "numpy.core" or module.startswith("numpy.core.")):
            module = "numpy._core" + module[len("numpy.core"):]
        return super().find_class(module, name)


def _frames_completed(data: bytes) -> int:
    """How many top-level frame dicts were fully read before a broken pickle stream fails.

    Replays the stream with the pure-Python unpickler and inspects its stacks at the failure: the
    bottom stack holds the frame list (frames of finished APPENDS batches); the next one holds the
    frames of the batch under way, the last of which is the partial frame when it is still being filled.
    """
    unpickler = _CountingUnpickler(io.BytesIO(data))
    try:
        unpickler.load()
        return 0
    except Exception:
        pass
    stacks = list(getattr(unpickler, "metastack", [])) + [unpickler.stack]
    if not stacks or not stacks[0] or not isinstance(stacks[0][0], list):
        return 0
    done = len(stacks[0][0])
    if len(stacks) > 1:
        batch = [item for item in stacks[1] if isinstance(item, dict)]
        partial = len(stacks) > 2  # a deeper mark is open: the last dict of the batch is unfinished
        done += len(batch) - (1 if partial and batch else 0)
    return done


def load_frame_dicts(path: str | Path) -> list[dict[str, Any]]:
    """Load the raw frame-dict list of a log pickle.

    Raises:
        MissingDataError: the file does not exist.
        DataFormatError: the file is truncated/corrupt (naming the frame it failed at) or not a list of dicts.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError as exc:
        raise MissingDataError(f"log file {path} does not exist",
                               fix="check OPENSCENE_DATA_ROOT / --data-root and the split name") from exc
    try:
        frames = _CompatUnpickler(io.BytesIO(data)).load()
    except Exception as exc:  # truncated or corrupt stream
        failed_at = _frames_completed(data)
        raise DataFormatError(
            f"log file {path} is truncated or corrupt: reading failed at frame {failed_at} "
            f"({type(exc).__name__}: {exc})",
            expected="a pickled list of OpenScene frame dicts",
            fix="re-download or regenerate this log, or pass --skip-bad to record it and go on") from exc
    if not isinstance(frames, list) or not all(isinstance(f, dict) for f in frames):
        raise DataFormatError(f"log file {path} holds a {type(frames).__name__}",
                              expected="a list of frame dicts (OpenScene navsim_logs format)")
    return frames


def _as_array(value: Any, shape: tuple[int, ...], dtype: Any, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=dtype)
    if arr.shape != shape:
        raise ValueError(f"{what} has shape {arr.shape}, expected {shape}")
    return arr


def _parse_annotations(anns: Any) -> Annotations:
    if not isinstance(anns, dict):
        raise ValueError(f"anns is a {type(anns).__name__}, expected a dict")
    boxes = np.asarray(anns["gt_boxes"], dtype=np.float64).reshape(-1, 7)
    n = boxes.shape[0]
    names = np.asarray(anns["gt_names"]).astype(str).reshape(-1)
    vel = np.asarray(anns["gt_velocity_3d"], dtype=np.float64).reshape(-1, 3)
    inst = np.asarray(list(anns["instance_tokens"]), dtype=object).reshape(-1)
    track = np.asarray(list(anns["track_tokens"]), dtype=object).reshape(-1)
    lengths = {"gt_boxes": n, "gt_names": len(names), "gt_velocity_3d": len(vel),
               "instance_tokens": len(inst), "track_tokens": len(track)}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"anns fields have unequal lengths {lengths}")
    unknown = sorted(set(names) - set(KNOWN_NAMES))
    if unknown:
        raise ValueError(f"anns gt_names holds unknown categories {unknown}, expected {list(KNOWN_NAMES)}")
    return Annotations(boxes=boxes, names=names, velocity_3d=vel, instance_tokens=inst, track_tokens=track)


def _parse_camera(cam: Any) -> Camera:
    if not isinstance(cam, dict) or not cam:
        return Camera(data_path=None)

    def opt(key: str, shape: tuple[int, ...]) -> np.ndarray | None:
        return None if cam.get(key) is None else _as_array(cam[key], shape, np.float64, key)

    return Camera(data_path=cam.get("data_path"), sensor2lidar_rotation=opt("sensor2lidar_rotation", (3, 3)),
                  sensor2lidar_translation=opt("sensor2lidar_translation", (3,)),
                  intrinsics=opt("cam_intrinsic", (3, 3)), distortion=opt("distortion", (5,)))


def parse_frame(d: dict[str, Any]) -> Frame:
    """Turn one OpenScene frame dict into a `Frame` (ValueError/KeyError on malformed content)."""
    missing = [k for k in REQUIRED_KEYS if k not in d]
    if missing:
        raise KeyError(f"missing keys {missing}")
    location = _LOG_MAP_ALIASES.get(d["map_location"], d["map_location"])
    if location not in MAP_LOCATIONS:
        raise ValueError(f"map_location {d['map_location']!r} is not one of {list(MAP_LOCATIONS)}")
    cams = d["cams"]
    if not isinstance(cams, dict):
        raise ValueError(f"cams is a {type(cams).__name__}, expected a dict of the 8 cameras")
    upper = {str(k).upper(): v for k, v in cams.items()}
    absent = [c for c in CAMERA_NAMES if c not in upper]
    if absent:
        raise ValueError(f"cams lacks {absent}; NAVSIM requires all 8 cameras {list(CAMERA_NAMES)}")
    lidar_path = d["lidar_path"]
    if lidar_path is not None and not isinstance(lidar_path, str):
        lidar_path = str(lidar_path)
    can_bus = d.get("can_bus")
    return Frame(
        token=str(d["token"]),
        timestamp_us=int(d["timestamp"]),
        log_name=str(d["log_name"]),
        map_location=location,
        scene_token=str(d["scene_token"]),
        roadblock_ids=tuple(str(r) for r in d["roadblock_ids"]),
        traffic_lights=tuple((int(cid), bool(red)) for cid, red in d["traffic_lights"]),
        ego_translation=_as_array(d["ego2global_translation"], (3,), np.float64, "ego2global_translation"),
        ego_rotation=_as_array(d["ego2global_rotation"], (4,), np.float64, "ego2global_rotation"),
        ego_dynamic_state=_as_array(d["ego_dynamic_state"], (4,), np.float64, "ego_dynamic_state"),
        driving_command=_as_array(d["driving_command"], (4,), np.int64, "driving_command"),
        annotations=_parse_annotations(d["anns"]) if d.get("anns") is not None else None,
        lidar_path=lidar_path,
        cameras={c: _parse_camera(upper[c]) for c in CAMERA_NAMES},
        log_token=str(d.get("log_token", "")),
        scene_name=str(d.get("scene_name", "")),
        frame_idx=int(d.get("frame_idx", 0)),
        vehicle_name=str(d.get("vehicle_name", "")),
        lidar2ego_translation=np.asarray(d.get("lidar2ego_translation", np.zeros(3)), dtype=np.float64),
        lidar2ego_rotation=np.asarray(d.get("lidar2ego_rotation", [1.0, 0.0, 0.0, 0.0]), dtype=np.float64),
        can_bus=None if can_bus is None else np.asarray(can_bus, dtype=np.float64),
        sample_prev=d.get("sample_prev"),
        sample_next=d.get("sample_next"),
        extra={k: v for k, v in d.items() if k not in _MODEL_KEYS},
    )


def read_log(path: str | Path) -> Log:
    """Read a log pickle into a typed `Log`.

    Raises:
        MissingDataError: no such file.
        DataFormatError: truncated/corrupt file or a malformed frame; the message names the file, the
            frame index and (when readable) the frame's token.
    """
    path = Path(path)
    dicts = load_frame_dicts(path)
    frames = []
    for i, d in enumerate(dicts):
        try:
            frames.append(parse_frame(d))
        except (KeyError, ValueError, TypeError) as exc:
            token = d.get("token", "?") if isinstance(d, dict) else "?"
            raise DataFormatError(f"log file {path}, frame {i} (token {token}): {exc}",
                                  expected="an OpenScene frame dict (shared/spec/navsim-data.md 1.2)",
                                  fix="regenerate or re-download this log, or pass --skip-bad") from exc
    return Log(name=path.stem, frames=tuple(frames), path=path)


def _camera_dict(cam: Camera) -> dict[str, Any]:
    if cam.data_path is None and cam.intrinsics is None:
        return {}
    out: dict[str, Any] = {"data_path": cam.data_path}
    for key, value in (("sensor2lidar_rotation", cam.sensor2lidar_rotation),
                       ("sensor2lidar_translation", cam.sensor2lidar_translation),
                       ("cam_intrinsic", cam.intrinsics), ("distortion", cam.distortion)):
        if value is not None:
            out[key] = np.asarray(value)
    return out


def _homogeneous(rotation_wxyz: np.ndarray, translation: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(rotation_wxyz, dtype=np.float64) / np.linalg.norm(rotation_wxyz)
    rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = translation
    return out


def frame_to_dict(frame: Frame) -> dict[str, Any]:
    """The OpenScene frame dict of a `Frame`, with every key of the published format."""
    vx, vy, ax, ay = (float(v) for v in frame.ego_dynamic_state)
    can_bus = frame.can_bus
    if can_bus is None:
        can_bus = np.zeros(18)
        can_bus[:3] = frame.ego_translation
        can_bus[3:7] = frame.ego_rotation
        can_bus[7:9] = (ax, ay)
        can_bus[10:12] = (vx, vy)
    ego2global = _homogeneous(frame.ego_rotation, frame.ego_translation)
    lidar2ego = _homogeneous(frame.lidar2ego_rotation, frame.lidar2ego_translation)
    d: dict[str, Any] = {
        "token": frame.token,
        "frame_idx": int(frame.frame_idx),
        "timestamp": int(frame.timestamp_us),
        "log_name": frame.log_name,
        "log_token": frame.log_token,
        "scene_name": frame.scene_name,
        "scene_token": frame.scene_token,
        "map_location": frame.map_location,
        "roadblock_ids": list(frame.roadblock_ids),
        "vehicle_name": frame.vehicle_name,
        "can_bus": np.asarray(can_bus, dtype=np.float64),
        "lidar_path": frame.lidar_path if frame.lidar_path is not None else "",
        "lidar2ego_translation": np.asarray(frame.lidar2ego_translation, dtype=np.float64),
        "lidar2ego_rotation": [float(v) for v in frame.lidar2ego_rotation],
        "ego2global_translation": np.asarray(frame.ego_translation, dtype=np.float64),
        "ego2global_rotation": np.asarray(frame.ego_rotation, dtype=np.float64),
        "ego_dynamic_state": [vx, vy, ax, ay],
        "traffic_lights": [(int(c), bool(r)) for c, r in frame.traffic_lights],
        "driving_command": np.asarray(frame.driving_command, dtype=np.int64),
        "cams": {c: _camera_dict(frame.cameras.get(c, Camera(None))) for c in CAMERA_NAMES},
        "sample_prev": frame.sample_prev,
        "sample_next": frame.sample_next,
        "ego2global": ego2global,
        "lidar2ego": lidar2ego,
        "lidar2global": ego2global @ lidar2ego,
    }
    if frame.annotations is not None:
        a = frame.annotations
        d["anns"] = {
            "gt_boxes": np.asarray(a.boxes, dtype=np.float64).reshape(-1, 7),
            "gt_names": np.asarray(a.names, dtype=str),
            "gt_velocity_3d": np.asarray(a.velocity_3d, dtype=np.float64).reshape(-1, 3),
            "instance_tokens": [str(t) for t in a.instance_tokens],
            "track_tokens": [str(t) for t in a.track_tokens],
        }
    d.update(frame.extra)
    return d


def numpy1_compatible_reduce(obj: Any) -> Any:
    """A pickler `reducer_override` whose numpy objects reference only module paths numpy 1.x and 2 share.

    NAVSIM pins numpy 1.23, which has no `numpy._core`; numpy 2 pickles arrays through
    `numpy._core.*` functions. Here an array is stored as `numpy.ndarray(shape, dtype, buffer)` and a
    numpy scalar as `numpy.<type>(value)` (both classes live in `numpy` under either version), so a file
    written under numpy 2 loads under numpy 1.x, as real OpenScene logs (pickled with numpy 1.x) do.
    Returns NotImplemented for everything else (pickle's default).
    """
    if type(obj) is np.ndarray:
        if obj.dtype.hasobject:
            if obj.ndim == 1:
                return np.array, (obj.tolist(), object)
            return NotImplemented
        arr = np.ascontiguousarray(obj)
        return np.ndarray, (arr.shape, arr.dtype, bytearray(arr.tobytes()))
    if isinstance(obj, np.generic) and not isinstance(obj, np.void):
        return type(obj), (obj.item(),)
    return NotImplemented


class _Numpy1CompatPickler(pickle.Pickler):
    """Pickler with `numpy1_compatible_reduce`."""

    def reducer_override(self, obj: Any) -> Any:
        return numpy1_compatible_reduce(obj)


def dumps_numpy1_compatible(obj: Any) -> bytes:
    """Pickle (protocol 5, as OpenScene) so that numpy 1.x and numpy 2 can both load the result."""
    buffer = io.BytesIO()
    _Numpy1CompatPickler(buffer, protocol=pickle.HIGHEST_PROTOCOL).dump(obj)
    return buffer.getvalue()


def write_log(path: str | Path, log: Log | Sequence[Frame]) -> Path:
    """Write a log pickle atomically (protocol 5, loadable under numpy 1.x and 2); returns the path."""
    frames = log.frames if isinstance(log, Log) else tuple(log)
    payload = dumps_numpy1_compatible([frame_to_dict(f) for f in frames])
    with atomic_path(path) as tmp:
        tmp.write_bytes(payload)
    return Path(path)


def list_logs(log_dir: str | Path, log_names: Iterable[str] | None = None) -> list[Path]:
    """The `.pkl` log files of a `navsim_logs/<split>` folder, sorted by name.

    Args:
        log_dir: the folder.
        log_names: keep only these log names (file stems); names without a file are reported.
    Raises:
        MissingDataError: the folder does not exist.
        EmptySelectionError: nothing matched.
    """
    log_dir = Path(log_dir)
    if not log_dir.is_dir():
        raise MissingDataError(f"log folder {log_dir} does not exist",
                               expected="$OPENSCENE_DATA_ROOT/navsim_logs/<split>/ with one .pkl per log",
                               fix="set OPENSCENE_DATA_ROOT or pass --data-root, and check the split's data_split")
    paths = sorted(p for p in log_dir.iterdir() if p.suffix == ".pkl" and p.is_file())
    if log_names is not None:
        wanted = set(log_names)
        paths = [p for p in paths if p.stem in wanted]
        absent = wanted - {p.stem for p in paths}
        if absent:
            logger.warning("%d log names of the filter have no file in %s (e.g. %s)", len(absent), log_dir,
                           sorted(absent)[:3])
    if not paths:
        raise EmptySelectionError(f"no log files selected in {log_dir}",
                                  fix="check the split's log_names and that the logs were downloaded/generated")
    return paths


__all__ = ["read_log", "write_log", "list_logs", "load_frame_dicts", "parse_frame", "frame_to_dict",
           "REQUIRED_KEYS"]
