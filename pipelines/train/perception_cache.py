"""CdDrive's CPU recipe: the perception trunk of a trained run, loaded, frozen and computed once per scene.

    load_trunk(model, run, data)          copy a trained run's trunk (TransFuser or CdDrive) into the model,
                                          refusing a run of another perception config, vocabulary or store
    freeze_trunk(model)                   the trunk stops learning (requires_grad off, kept in eval mode)
    perception_cache(model, data, ...)    the frozen trunk's outputs for every training scene, computed once
                                          and stored as float32 .npy files keyed by the trunk's weights and the
                                          store, so the heads train at many times the end-to-end speed
    CachedDataset / collate_cached        the store's samples with their cached trunk outputs

Why: a trunk trained as TransFuser (an L1 trajectory head on its ego query) puts the ego's future in the ego
query the refiner reads; trained end to end from scratch on a CPU budget, CdDrive's ego query carried none of
it and the refiner collapsed onto its anchors (benchmarks/refiner_probe.py).

The cache is exact: the heads see bit for bit what the frozen trunk computes live (tests compare the two).
Layout of a cache directory: manifest.json (stage "perception-cache": the key, the trunk's weight hash, the
store, its token hash, the field shapes) and one (N, ...) float32 .npy per Trunk field, rows in the store's
order. It is written into a temporary sibling and renamed into place, so an interrupted build leaves nothing.
"""
from __future__ import annotations

import hashlib
import logging
import os
import shutil
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from ..core.errors import DataFormatError, ManifestMismatchError, MissingDataError
from ..core.manifest import content_key, read_manifest, write_manifest
from ..features.batch import FeatureBatch, PlannerInputs, PlannerTargets
from ..planner.checkpoint import load_checkpoint
from ..planner.config import PlannerConfig
from ..planner.perception import TRUNK_FIELDS, PerceptionModule, Trunk

log = logging.getLogger(__name__)
STAGE = "perception-cache"
FORMAT = "cddrive-perception-cache/1"
#: the PlannerConfig fields the trunk's architecture depends on: a run to load must agree on every one
TRUNK_CONFIG_FIELDS = ("use_camera", "resnet_layers", "resnet_width", "camera_hw", "camera_scale", "lidar_size",
                       "lidar_scale", "gpt_layers", "gpt_heads", "img_anchors", "lidar_anchors", "bev_grid",
                       "d_model", "n_heads", "d_ffn", "tf_layers", "fpn_channels", "num_agents")


def trunk_state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The trunk's entries of a model's state dict (keys `perception.<trunk module>...`)."""
    prefixes = tuple(f"perception.{m}" for m in PerceptionModule.TRUNK_MODULES)
    return {k: v for k, v in model.state_dict().items() if k.startswith(prefixes)}


def trunk_hash(model: torch.nn.Module) -> str:
    """sha256 (16 hex) of the trunk's weights and buffers, in key order."""
    h = hashlib.sha256()
    for key, value in sorted(trunk_state(model).items()):
        h.update(key.encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def load_trunk(model: torch.nn.Module, run: str | Path, cfg: PlannerConfig, vocab_hash: str,
               train_store_hash: str | None) -> dict[str, Any]:
    """Copy the trunk of a trained run (`cddrive train` checkpoint or run directory) into `model`.

    Args:
        model: CdDrive (or TransFuser) whose trunk is overwritten.
        cfg: the model's config; every TRUNK_CONFIG_FIELDS entry must equal the run's.
        vocab_hash: the vocabulary of the data trained on now; the run's must be the same.
        train_store_hash: the config hash of the training store now; the run must have trained on it.
    Returns:
        provenance for the manifest: path, preset, kind, trunk hash.
    Raises:
        MissingDataError / DataFormatError: no such run, a corrupt checkpoint.
        ManifestMismatchError: a run of another trunk config, vocabulary or store (naming both and the fix).
    """
    ckpt = load_checkpoint(run)
    where = ckpt["path"]
    theirs = ckpt["config"]["model"]
    for name in TRUNK_CONFIG_FIELDS:
        mine, have = getattr(cfg, name), theirs.get(name)
        if (list(mine) if isinstance(mine, tuple) else mine) != (list(have) if isinstance(have, tuple) else have):
            raise ManifestMismatchError(f"--init-perception {where} has model.{name} = {have!r}",
                                        expected=f"the model's {name} = {mine!r}",
                                        fix="train the perception run with the same perception sizes "
                                            "(e.g. --preset transfuser-small for the CPU presets), or set them here")
    data = ckpt.get("data", {})
    if data.get("vocabulary") != vocab_hash:
        raise ManifestMismatchError(f"--init-perception {where} was trained with vocabulary {data.get('vocabulary')}",
                                    expected=f"the vocabulary of the features given now ({vocab_hash})",
                                    fix="train the perception run on the same feature store and vocabulary")
    store = data.get("manifests", {}).get("train_features")
    if train_store_hash is not None and store != train_store_hash:
        raise ManifestMismatchError(f"--init-perception {where} was trained on feature store {store}",
                                    expected=f"the training store given now ({train_store_hash})",
                                    fix="train the perception run on the same --features store (a trunk that "
                                        "saw other scenes would leak them into this run's validation)")
    state = {k: v for k, v in ckpt["state"]["model"].items()
             if k.startswith(tuple(f"perception.{m}" for m in PerceptionModule.TRUNK_MODULES))}
    missing = set(trunk_state(model)) - set(state)
    if missing:
        raise ManifestMismatchError(f"--init-perception {where} lacks trunk weights (e.g. {sorted(missing)[:3]})",
                                    fix="pass a TransFuser or CdDrive run of this cddrive version")
    model.load_state_dict(state, strict=False)
    return {"path": where, "preset": ckpt["config"].get("preset"), "kind": theirs.get("kind"),
            "trunk_sha256": trunk_hash(model)}


def freeze_trunk(model: torch.nn.Module) -> None:
    """Stop the trunk learning: no gradients, eval mode (BatchNorm statistics and dropout fixed) even when
    the model is put in training mode (CdDrive.train keeps it so)."""
    for name in PerceptionModule.TRUNK_MODULES:
        module = getattr(model.perception, name)
        module.requires_grad_(False)
        if isinstance(module, torch.nn.Module):
            module.eval()
    model.trunk_frozen = True


@dataclass(frozen=True)
class PerceptionCache:
    """The opened cache: directory, key, and one read-only (N, ...) float32 memory map per Trunk field."""

    directory: Path
    key: str
    arrays: dict[str, np.ndarray]

    def __len__(self) -> int:
        return int(self.arrays[TRUNK_FIELDS[0]].shape[0])

    def rows(self, i: int) -> dict[str, np.ndarray]:
        return {f: self.arrays[f][i] for f in TRUNK_FIELDS}


def _tokens_hash(tokens: Sequence[str]) -> str:
    return hashlib.sha256("\n".join(tokens).encode()).hexdigest()[:16]


def cache_key(trunk_sha: str, store_hash: str, tokens: Sequence[str]) -> str:
    return content_key(FORMAT, trunk_sha, store_hash, _tokens_hash(tokens))


def open_cache(directory: str | Path, key: str, tokens: Sequence[str]) -> PerceptionCache:
    """Open a built cache, refusing one of another trunk, store or scene list.

    Raises:
        MissingDataError: no cache there. ManifestMismatchError: another key or scene list (the fix names
        the directory to delete). DataFormatError: a damaged field file.
    """
    directory = Path(directory)
    m = read_manifest(directory, stage=STAGE)
    fix = f"delete {directory} (the next run rebuilds it) or point perception_cache elsewhere"
    if m.dims.get("key") != key:
        raise ManifestMismatchError(f"perception cache {directory} was built for key {m.dims.get('key')} "
                                    f"(trunk {m.inputs.get('trunk_sha256')}, store {m.inputs.get('store_hash')})",
                                    expected=f"key {key}: this run's trunk and training store", fix=fix)
    if m.dims.get("tokens_sha256") != _tokens_hash(tokens) or int(m.dims.get("N", -1)) != len(tokens):
        raise ManifestMismatchError(f"perception cache {directory} holds {m.dims.get('N')} scenes of another list",
                                    expected=f"the {len(tokens)} scenes of the training store", fix=fix)
    arrays = {}
    for f in TRUNK_FIELDS:
        path = directory / f"{f}.npy"
        try:
            arr = np.load(path, mmap_mode="r")
        except (OSError, ValueError) as exc:
            raise DataFormatError(f"perception cache file {path} cannot be read ({exc})",
                                  expected=f"a (N, ...) float32 array written by cddrive", fix=fix) from exc
        if arr.dtype != np.float32 or arr.shape[0] != len(tokens) or list(arr.shape[1:]) != m.dims["shapes"][f]:
            raise DataFormatError(f"perception cache file {path} has shape {arr.shape} {arr.dtype}",
                                  expected=f"({len(tokens)}, {m.dims['shapes'][f]}) float32", fix=fix)
        arrays[f] = arr
    return PerceptionCache(directory, key, arrays)


@torch.no_grad()
def build_cache(perception: PerceptionModule, dataset: Dataset, collate: Callable[[list[Any]], FeatureBatch],
                directory: str | Path, key: str, provenance: dict[str, Any], *, batch_size: int = 32,
                device: torch.device | str = "cpu", progress: Callable[[int, int], None] | None = None) -> Path:
    """Compute the trunk of every scene of `dataset` (in order, eval mode) into `directory` (atomic)."""
    directory = Path(directory)
    tmp = directory.with_name(f".{directory.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    was_training = perception.training
    perception.eval()
    n = len(dataset)
    maps: dict[str, np.ndarray] = {}
    try:
        for start in range(0, n, batch_size):
            idx = list(range(start, min(n, start + batch_size)))
            batch = collate([dataset[i] for i in idx]).to(device)
            t = perception.trunk(batch.inputs)
            for f in TRUNK_FIELDS:
                value = getattr(t, f).float().cpu().numpy()
                if f not in maps:
                    maps[f] = np.lib.format.open_memmap(tmp / f"{f}.npy", mode="w+", dtype=np.float32,
                                                        shape=(n, *value.shape[1:]))
                maps[f][idx[0]:idx[-1] + 1] = value
            if progress is not None:
                progress(idx[-1] + 1, n)
        shapes = {f: list(a.shape[1:]) for f, a in maps.items()}
        for a in maps.values():
            a.flush()
        maps.clear()
        write_manifest(tmp, STAGE, None, inputs=provenance,
                       dims={"key": key, "format": FORMAT, "N": n, "tokens_sha256": provenance["tokens_sha256"],
                             "shapes": shapes})
        shutil.rmtree(directory, ignore_errors=True)
        os.replace(tmp, directory)
    except BaseException:
        maps.clear()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        perception.train(was_training)
    return directory


def perception_cache(model: torch.nn.Module, dataset: Dataset, collate: Callable[[list[Any]], FeatureBatch],
                     tokens: Sequence[str], store_hash: str, root: str | Path, *, build: bool = True,
                     device: torch.device | str = "cpu", progress: Callable[[int, int], None] | None = None
                     ) -> PerceptionCache:
    """Open the cache of this trunk and store under `root` (`root/<key>`), building it first when absent.

    build=False (processes other than the main one) only opens it."""
    sha = trunk_hash(model)
    key = cache_key(sha, store_hash, tokens)
    directory = Path(root) / key
    if build and not is_built(directory):
        log.info("perception cache: computing the frozen trunk of %d scenes -> %s", len(tokens), directory)
        build_cache(model.perception, dataset, collate, directory, key,
                    {"trunk_sha256": sha, "store_hash": store_hash, "tokens_sha256": _tokens_hash(tokens)},
                    device=device, progress=progress)
    if not is_built(directory):
        raise MissingDataError(f"no perception cache at {directory}", fix="let the main process build it first")
    return open_cache(directory, key, tokens)


def is_built(directory: str | Path) -> bool:
    """Whether a cache directory is in place (it appears only once complete)."""
    return (Path(directory) / "manifest.json").is_file()


def cache_directory(model: torch.nn.Module, store_hash: str, tokens: Sequence[str], root: str | Path) -> Path:
    """Where `perception_cache` keeps the cache of this model's trunk and this store."""
    return Path(root) / cache_key(trunk_hash(model), store_hash, tokens)


@dataclass(frozen=True)
class CachedBatch:
    """A FeatureBatch plus the cached trunk outputs of its scenes."""

    tokens: tuple[str, ...]
    inputs: PlannerInputs
    targets: PlannerTargets
    trunk: Trunk

    def to(self, device: torch.device | str, non_blocking: bool = False) -> "CachedBatch":
        t = Trunk(**{f.name: getattr(self.trunk, f.name).to(device, non_blocking=non_blocking) for f in fields(Trunk)})
        return CachedBatch(self.tokens, self.inputs.to(device, non_blocking), self.targets.to(device, non_blocking), t)


class CachedDataset(Dataset):
    """The training store's samples (camera input not decoded: the trunk is cached) with their trunk rows."""

    def __init__(self, base: Dataset, cache: PerceptionCache):
        if len(base) != len(cache):
            raise ManifestMismatchError(f"perception cache {cache.directory} has {len(cache)} scenes",
                                        expected=f"{len(base)}, the training store's")
        self.base, self.cache = base, cache

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i: int):
        return self.base[i], self.cache.rows(i)


def collate_cached(items: Sequence[tuple[Any, dict[str, np.ndarray]]], base_collate: Callable) -> CachedBatch:
    batch = base_collate([s for s, _ in items])
    trunk = Trunk(**{f: torch.from_numpy(np.stack([r[f] for _, r in items])) for f in TRUNK_FIELDS})
    return CachedBatch(batch.tokens, batch.inputs, batch.targets, trunk)
