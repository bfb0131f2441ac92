"""The trajectory-vocabulary file: a (K, n, 3) float `.npy` plus a JSON manifest next to it.

The array layout is WoTE's (`trajectory_anchors_256.npy`, navsim-data.md 6.1): K entries of n poses
(x m, y m, heading rad) in the current rear-axle frame at t = dt, 2 dt, ..., n dt, saved with `np.save`
(no pickle). So a WoTE file can be used here and ours in WoTE. The manifest (`<stem>.json`) records

    {"schema": "cddrive.vocabulary", "schema_version": 1, "source": ..., "K": ...,
     "sampling": {"num_poses": n, "interval_s": dt}, "seed": ..., "algorithm": ..., "heading_weight": ...,
     "inertia": ..., "n_trajectories": ...}

Only a JSON that declares this schema is read as the manifest: any other `<stem>.json` beside a `.npy`
(e.g. `candidates.json` holding names next to `candidates.npy`) is not ours and is ignored (debug log).

`load_vocabulary` also reads files without a manifest: WoTE's (K, 8, 3) and DiffusionDrive's
`kmeans_navsim_traj_20.npy` (K, 8, 2) x, y only (6.3), whose headings are then derived from the
direction of travel between consecutive poses. Both upstream files are 0.5 s apart; that is assumed
when no manifest says otherwise.

A loaded vocabulary keeps the dtype of its file (float16, float32 or float64): WoTE's float32 anchors and
ours stay float32, a float64 file is scored with its float64 poses. NAVSIM itself converts a trajectory's
poses to float64 before scoring (`evaluate/pdm_score.py::transform_trajectory`), which is exact, so
neither dtype is rounded on the way to the scorer. `build-vocab` writes float32.
"""
from __future__ import annotations

import io
import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.core.atomic import write_bytes_atomic, write_json_atomic
from pipelines.core.errors import DataFormatError, InvalidTrajectoryError, MissingDataError
from pipelines.core.geometry import heading_from_xy

logger = logging.getLogger(__name__)

VOCAB_NAME = "vocabulary.npy"
#: The `schema` a vocabulary manifest declares (and its version); JSON files without it are not manifests.
MANIFEST_SCHEMA = "cddrive.vocabulary"
MANIFEST_SCHEMA_VERSION = 1
#: Pose interval of WoTE's and DiffusionDrive's files (NAVSIM's 0.5 s frames), used without a manifest.
DEFAULT_INTERVAL_S = 0.5
#: File dtypes a loaded vocabulary keeps (any other float dtype is read as float64).
_KEPT_DTYPES = (np.dtype(np.float16), np.dtype(np.float32), np.dtype(np.float64))


@dataclass(frozen=True)
class VocabularyManifest:
    """The JSON sidecar of a vocabulary file (keys as written)."""

    source: str
    K: int
    num_poses: int
    interval_s: float
    seed: int | None = None
    algorithm: str | None = None
    heading_weight: float | None = None
    inertia: float | None = None
    n_trajectories: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        extra = d.pop("extra")
        d["sampling"] = {"num_poses": d.pop("num_poses"), "interval_s": d.pop("interval_s")}
        d.update(extra)
        d.update(schema=MANIFEST_SCHEMA, schema_version=MANIFEST_SCHEMA_VERSION)
        return d

    @classmethod
    def from_json(cls, data: dict[str, Any], path: Path) -> "VocabularyManifest":
        try:
            sampling = data["sampling"]
            known = {"source", "K", "sampling", "seed", "algorithm", "heading_weight", "inertia", "n_trajectories",
                     "schema", "schema_version"}
            return cls(source=str(data["source"]), K=int(data["K"]), num_poses=int(sampling["num_poses"]),
                       interval_s=float(sampling["interval_s"]), seed=data.get("seed"),
                       algorithm=data.get("algorithm"), heading_weight=data.get("heading_weight"),
                       inertia=data.get("inertia"), n_trajectories=data.get("n_trajectories"),
                       extra={k: v for k, v in data.items() if k not in known})
        except (KeyError, TypeError, ValueError) as exc:
            raise DataFormatError(f"vocabulary manifest {path} lacks or mistypes {exc}",
                                  expected="keys source, K, sampling{num_poses, interval_s}",
                                  fix="rebuild the vocabulary with `cddrive build-vocab`, or delete the JSON") from exc


@dataclass(frozen=True, eq=False)
class Vocabulary:
    """A loaded vocabulary.

    poses: (K, n, 3) in the file's float dtype (x m, y m, heading rad), local frame.
    interval_s: pose interval (s).
    heading_source: "file" (stored) or "derived_from_xy" (an (K, n, 2) file; heading from travel direction).
    manifest: the sidecar, or one inferred from the array when there is none.
    path: the .npy file.
    """

    poses: np.ndarray
    interval_s: float
    heading_source: str
    manifest: VocabularyManifest
    path: Path | None = None

    @property
    def K(self) -> int:  # noqa: N802 (the paper's name)
        return int(self.poses.shape[0])

    @property
    def num_poses(self) -> int:
        return int(self.poses.shape[1])


def manifest_path(npy_path: str | Path) -> Path:
    """The JSON sidecar of a vocabulary `.npy` (same stem)."""
    return Path(npy_path).with_suffix(".json")


def save_vocabulary(path: str | Path, poses: np.ndarray, manifest: VocabularyManifest) -> tuple[Path, Path]:
    """Write the vocabulary `.npy` (float32, no pickle) and its JSON manifest, both atomically.

    Args:
        path: target `.npy` path.
        poses: (K, n, 3) entries.
        manifest: its description; K and num_poses must match `poses`.
    Returns:
        (npy path, json path).
    """
    path = Path(path)
    poses = np.asarray(poses)
    _check_poses(poses, path, allow_xy=False)
    if (manifest.K, manifest.num_poses) != poses.shape[:2]:
        raise InvalidTrajectoryError(f"manifest says K={manifest.K}, n={manifest.num_poses}",
                                     expected=f"the array's K={poses.shape[0]}, n={poses.shape[1]}")
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(poses, dtype=np.float32), allow_pickle=False)
    write_bytes_atomic(path, buf.getvalue())
    json_path = write_json_atomic(manifest_path(path), manifest.to_json())
    return path, json_path


def _check_poses(poses: np.ndarray, path: Path, *, allow_xy: bool) -> None:
    dims = (2, 3) if allow_xy else (3,)
    if poses.ndim != 3 or poses.shape[2] not in dims or poses.shape[0] < 1 or poses.shape[1] < 1:
        raise InvalidTrajectoryError(
            f"vocabulary {path} has shape {poses.shape}",
            expected="(K, n, 3) x, y, heading (WoTE) " + ("or (K, n, 2) x, y (DiffusionDrive)" if allow_xy else ""))
    if not np.issubdtype(poses.dtype, np.floating):
        raise InvalidTrajectoryError(f"vocabulary {path} has dtype {poses.dtype}", expected="a float array")
    if not np.isfinite(poses).all():
        row = int(np.flatnonzero(~np.isfinite(poses.reshape(len(poses), -1)).all(axis=1))[0])
        raise InvalidTrajectoryError(f"vocabulary {path} entry {row} holds NaN/inf", expected="finite poses")


def _read_manifest_json(mpath: Path) -> dict[str, Any] | None:
    """The vocabulary manifest at `mpath`, or None when there is none: no file, or a JSON file that does not
    declare `schema: cddrive.vocabulary` (someone else's file with the same stem; ignored, debug log)."""
    if not mpath.is_file():
        return None
    try:
        data = json.loads(mpath.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        logger.debug("ignoring %s beside the vocabulary: not JSON (%s)", mpath, exc)
        return None
    if not isinstance(data, dict) or data.get("schema") != MANIFEST_SCHEMA:
        logger.debug("ignoring %s beside the vocabulary: it does not declare schema %r", mpath, MANIFEST_SCHEMA)
        return None
    return data


def load_vocabulary(path: str | Path, *, interval_s: float | None = None) -> Vocabulary:
    """Load a vocabulary: ours (with manifest), WoTE's (K, n, 3) or DiffusionDrive's (K, n, 2) `.npy`.

    Args:
        path: the `.npy` file, or a directory holding `vocabulary.npy`.
        interval_s: pose interval to assume when there is no manifest (default 0.5 s, as upstream).
    Raises:
        MissingDataError: no such file.
        DataFormatError: not a plain numeric .npy (e.g. pickled), or a manifest that disagrees with it.
        InvalidTrajectoryError: wrong shape or NaN entries.
    """
    path = Path(path)
    if path.is_dir():
        path = path / VOCAB_NAME
    if not path.is_file():
        raise MissingDataError(f"vocabulary file {path} does not exist",
                               fix="run `cddrive build-vocab`, or pass a WoTE/DiffusionDrive .npy file")
    try:
        poses = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise DataFormatError(f"vocabulary file {path} is not a plain .npy array: {exc}",
                              expected="an np.save'd float array (K, n, 3) or (K, n, 2), no pickle") from exc
    _check_poses(poses, path, allow_xy=True)
    heading_source = "file"
    dtype = poses.dtype if poses.dtype in _KEPT_DTYPES else np.dtype(np.float64)
    if poses.shape[2] == 2:
        poses = np.concatenate([poses.astype(np.float64), heading_from_xy(poses)[..., None]], axis=-1)
        heading_source = "derived_from_xy"
    poses = np.ascontiguousarray(poses, dtype=dtype)
    mpath = manifest_path(path)
    data = _read_manifest_json(mpath)
    if data is not None:
        if data.get("schema_version") != MANIFEST_SCHEMA_VERSION:
            raise DataFormatError(f"vocabulary manifest {mpath} has schema_version {data.get('schema_version')!r}",
                                  expected=f"{MANIFEST_SCHEMA_VERSION}", fix="rebuild it with `cddrive build-vocab`")
        manifest = VocabularyManifest.from_json(data, mpath)
        if (manifest.K, manifest.num_poses) != poses.shape[:2]:
            raise DataFormatError(f"vocabulary manifest {mpath} says K={manifest.K}, n={manifest.num_poses}",
                                  expected=f"the array's K={poses.shape[0]}, n={poses.shape[1]}",
                                  fix="rebuild the vocabulary; the .npy and .json belong together")
        if interval_s is not None and abs(interval_s - manifest.interval_s) > 1e-9:
            raise DataFormatError(f"vocabulary {path} has interval_s = {manifest.interval_s}",
                                  expected=f"interval_s = {interval_s}")
    else:
        manifest = VocabularyManifest(source=f"external file {path.name}", K=poses.shape[0], num_poses=poses.shape[1],
                                      interval_s=interval_s or DEFAULT_INTERVAL_S)
        logger.info("vocabulary %s has no manifest; assuming %d poses at %.2f s", path, poses.shape[1],
                    manifest.interval_s)
    return Vocabulary(poses=poses, interval_s=manifest.interval_s, heading_source=heading_source,
                      manifest=manifest, path=path)


__all__ = ["Vocabulary", "VocabularyManifest", "save_vocabulary", "load_vocabulary", "heading_from_xy",
           "manifest_path", "VOCAB_NAME", "DEFAULT_INTERVAL_S"]
