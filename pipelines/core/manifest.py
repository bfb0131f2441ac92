"""Manifests between stages.

Every stage writes `manifest.json` next to its outputs: stage name, cddrive version, the resolved
config and its hash, the inputs it read, key dimensions (K, n, dt, ...), and counts; when the process
ran tasks on Ray, also `ray_cluster` (address, joined or started, how it was chosen, nodes, CPUs, Ray
version). The next stage reads it with `read_manifest` and `require`, which say exactly what does not match.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .atomic import write_json_atomic
from .config import config_hash, config_to_dict
from .errors import DataFormatError, ManifestMismatchError, MissingDataError
from .executors import ray_cluster

MANIFEST_NAME = "manifest.json"
CDDRIVE_VERSION = "0.1.0"


@dataclass(frozen=True)
class Manifest:
    stage: str
    version: str
    config: dict[str, Any]
    config_hash: str
    inputs: dict[str, Any] = field(default_factory=dict)
    dims: dict[str, Any] = field(default_factory=dict)
    counts: dict[str, Any] = field(default_factory=dict)
    created: str = ""
    ray_cluster: dict[str, Any] | None = None

    def require(self, *, stage: str | None = None, source: Path | None = None, fix: str | None = None,
                **dims: Any) -> None:
        """Raise ManifestMismatchError unless the stage and every given dimension match (`fix`: the advice)."""
        where = f" ({source})" if source else ""
        if stage is not None and self.stage != stage:
            raise ManifestMismatchError(
                f"input{where} was written by stage {self.stage!r}",
                expected=f"the output of stage {stage!r}",
                fix=f"point this command at the output directory of `cddrive {stage}`")
        for key, want in dims.items():
            have = self.dims.get(key)
            if have != want:
                raise ManifestMismatchError(
                    f"input{where} has {key} = {have!r}", expected=f"{key} = {want!r}",
                    fix=fix or f"rebuild the input with {key} = {want!r}, or run this stage with the input's {key}")


def write_manifest(directory: str | Path, stage: str, config: Any, *, inputs: dict[str, Any] | None = None,
                   dims: dict[str, Any] | None = None, counts: dict[str, Any] | None = None,
                   name: str = MANIFEST_NAME) -> Path:
    """Write a stage manifest (atomically) into `directory`; returns its path."""
    payload = {
        "stage": stage,
        "version": CDDRIVE_VERSION,
        "config": config_to_dict(config) if config is not None else {},
        "config_hash": config_hash(config) if config is not None else "",
        "inputs": inputs or {},
        "dims": dims or {},
        "counts": counts or {},
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    cluster = ray_cluster()
    if cluster is not None:  # provenance of a Ray run (a process-pool run writes no such key)
        payload["ray_cluster"] = cluster
    return write_json_atomic(Path(directory) / name, payload)


def read_manifest(directory_or_file: str | Path, *, stage: str | None = None, name: str = MANIFEST_NAME) -> Manifest:
    """Read a manifest from a directory (or the manifest file itself), optionally checking its stage."""
    path = Path(directory_or_file)
    if path.is_dir():
        path = path / name
    if not path.is_file():
        raise MissingDataError(f"no manifest at {path}",
                               fix=f"run `cddrive {stage or '<stage>'}` first, or point at its output directory")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        manifest = Manifest(**{k: data[k] for k in Manifest.__dataclass_fields__ if k in data})
    except (json.JSONDecodeError, TypeError, KeyError) as exc:
        raise DataFormatError(f"manifest {path} is not a cddrive manifest: {exc}",
                              fix="delete the directory and rerun the stage that writes it") from exc
    if stage is not None:
        manifest.require(stage=stage, source=path)
    return manifest


def content_key(*parts: Any) -> str:
    """A short stable hash (16 hex) of JSON-able parts (paths and other objects as their str)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def run_once(directory: str | Path, key: str, work: Callable[[bool], None], *, product: str | None = None,
             marker: str = "done.json", info: dict[str, Any] | None = None) -> bool:
    """Run `work` unless `directory` holds a finished run of the same `key` (a rerun skips finished steps).

    A marker file records the key and whether the run finished; `work(resume)` is called with resume = True
    when an unfinished run of the same key left its `product` (e.g. a checkpoint) to continue from.

    Returns:
        True when `work` ran, False when a finished run was reused.
    """
    directory = Path(directory)
    path = directory / marker
    state: dict[str, Any] = {}
    if path.is_file():
        try:
            state = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            state = {}
    have = product is None or (directory / product).exists()
    same = state.get("key") == key
    if same and state.get("finished") and have:
        return False
    directory.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, {**(info or {}), "key": key, "finished": False})
    work(same and have and product is not None)
    write_json_atomic(path, {**(info or {}), "key": key, "finished": True})
    return True
