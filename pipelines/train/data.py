"""What `cddrive train` trains on: datasets of FeatureBatch samples plus the facts the model is built from.

`TrainData` is the one seam between the trainer and the feature store: the store's torch Dataset (issue 8)
and the toy task (toy.py) both fill it, so the loop never knows where samples come from.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from ..features.batch import FeatureBatch, PlannerInputs, PlannerTargets


@dataclass(frozen=True)
class TrainData:
    """Attributes:
        train, val: datasets whose items `collate` turns into one FeatureBatch (val may be None).
        collate: list of items -> FeatureBatch.
        vocabulary: (K, n, 3) float32 anchors the targets were computed for.
        metric_names: the M PDM sub-scores of targets.pdm, in column order.
        benchmark: "v1" | "v2"; interval_s: pose spacing.
        has_camera: whether inputs carry camera tensors.
        manifest_hashes: provenance recorded in every checkpoint (store manifests, vocabulary hash).
        metric_cache: the metric-cache directory the targets came from (online targets), if known.
    """

    train: Dataset
    val: Dataset | None
    collate: Callable[[list[Any]], FeatureBatch]
    vocabulary: np.ndarray
    metric_names: tuple[str, ...]
    benchmark: str
    interval_s: float = 0.5
    has_camera: bool = True
    manifest_hashes: dict[str, str] = field(default_factory=dict)
    metric_cache: str | None = None


def vocabulary_hash(vocabulary: np.ndarray) -> str:
    """The vocabulary hash `cache-metrics` and `cache-features` record: sha256 of the (K, n, 3) poses as
    float64, 16 hex."""
    return hashlib.sha256(np.ascontiguousarray(vocabulary, dtype=np.float64).tobytes()).hexdigest()[:16]


def _cat(values: Sequence[Any]) -> Any:
    if values[0] is None:
        return None
    return torch.cat(values, dim=0)


def collate_batches(items: Sequence[FeatureBatch]) -> FeatureBatch:
    """Concatenate FeatureBatch items (each of any batch size) along the batch dimension."""
    inputs = PlannerInputs(*(_cat([getattr(i.inputs, f) for i in items]) for f in ("camera", "lidar", "status")))
    names = PlannerTargets.__dataclass_fields__
    targets = PlannerTargets(**{f: _cat([getattr(i.targets, f) for i in items]) for f in names})
    return FeatureBatch(tuple(t for i in items for t in i.tokens), inputs, targets)


def load_feature_data(features: str | Path | None, val_features: str | Path | None,
                      vocabulary: np.ndarray | None = None, cameras: bool | None = None) -> TrainData:
    """TrainData from `cddrive cache-features` stores (training split and held-out validation split).

    Args:
        features, val_features: store directories (val may be None: no validation).
        vocabulary: (K, n, 3) the anchors (the CLI loads the file the store's manifest names); its hash must
            be the one the store records.
        cameras: decode the camera input (None: where the stores have it; False for models without an image
            branch, which then skip the JPEG decoding).
    Raises:
        MissingDataError: no store given, or a build without the feature-store reader.
        ManifestMismatchError: the stores or the vocabulary do not belong together.
    """
    from ..core.errors import ManifestMismatchError, MissingDataError
    from ..core.manifest import read_manifest
    from ..pdm.config import TARGET_SUBSCORES
    if features is None:
        raise MissingDataError("no training features given",
                               fix="pass --features DIR (the output of `cddrive cache-features`), or --toy-scenes N "
                                   "for a smoke run on the built-in toy task")
    try:
        from ..features.dataset import FeatureDataset, collate_features  # issue 8: the feature store
    except ImportError:
        raise MissingDataError(f"cannot read the feature store {features}: this build has no feature-store reader",
                               fix="install a cddrive that includes `cddrive cache-features`, or use --toy-scenes N") \
            from None
    train = FeatureDataset(features, cameras=cameras)
    val = FeatureDataset(val_features, cameras=cameras) if val_features is not None else None
    dims = train.manifest.dims
    subscores = TARGET_SUBSCORES.get(str(dims.get("benchmark")), ())
    if not train.metric_names or not set(train.metric_names) <= set(subscores):
        raise ManifestMismatchError(f"feature store {features} holds PDM columns {list(train.metric_names)}",
                                    expected=f"the {dims.get('benchmark')} sub-scores {list(subscores)}",
                                    fix="rebuild it with this cddrive: `cddrive cache-features ... --overwrite`")
    if vocabulary is None:
        raise MissingDataError(f"no vocabulary for the store {features}", fix="pass --vocab FILE")
    vocabulary = np.asarray(vocabulary, dtype=np.float32)
    if vocabulary_hash(vocabulary) != dims.get("vocab_sha256"):
        raise ManifestMismatchError(f"vocabulary hash {vocabulary_hash(vocabulary)}",
                                    expected=f"the store's vocabulary {dims.get('vocab_sha256')} ({features})",
                                    fix="pass the vocabulary the store (and its targets) were built with (--vocab)")
    if val is not None:
        for key in ("vocab_sha256", "benchmark", "pdm_metric_names", "K", "n"):
            if val.manifest.dims.get(key) != dims.get(key):
                raise ManifestMismatchError(
                    f"validation store {val_features} has {key} = {val.manifest.dims.get(key)!r}",
                    expected=f"the training store's {dims.get(key)!r}",
                    fix="build both stores from the same vocabulary and targets version")
        if set(val.tokens) & set(train.tokens):
            raise ManifestMismatchError(f"validation store {val_features} shares scenes with {features}",
                                        fix="validate on a held-out split (e.g. synth_test, navtrain's val logs)")
    metric_cache = None
    targets_dir = train.manifest.inputs.get("targets_dir")
    if targets_dir and Path(targets_dir).is_dir():
        metric_cache = read_manifest(targets_dir).inputs.get("cache_dir")
    hashes = {"train_features": train.manifest.config_hash, "vocabulary": vocabulary_hash(vocabulary)}
    if val is not None:
        hashes["val_features"] = val.manifest.config_hash
    return TrainData(train, val, collate_features, vocabulary, tuple(train.metric_names), str(dims["benchmark"]),
                     0.5, train.load_cameras, hashes, metric_cache)
