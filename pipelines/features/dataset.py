"""The feature store as a torch Dataset, and the collate that turns samples into `FeatureBatch`.

    ds = FeatureDataset("out/features/synth_train")          # every scene of the store, in shard/row order
    loader = feature_loader(ds, batch_size=32, num_workers=2, shuffle=True, seed=0, device="cuda")
    for batch in loader:                                    # batch: pipelines.features.batch.FeatureBatch
        ...                                                 # on the device, the contract's dtypes

`FeatureDataset[i]` is a `FeatureSample` of numpy arrays as stored (uint8 counts and class ids, float32
states). The DataLoader's workers stack samples into a `CompactBatch` (`collate_compact`, stored dtypes, so
what crosses the process boundary and the bus is 5x smaller), and `FeatureLoader` converts each to the
contract's `FeatureBatch` on the target device: LiDAR counts / 5 -> float32 (exactly NAVSIM's values),
camera uint8 / 255 -> float32 channels-first (torchvision's ToTensor), class ids -> int64.
`collate_features` does both steps at once for code that wants a FeatureBatch straight from samples.
Shards are memory-mapped lazily in each worker process, so a Dataset pickles cheaply to DataLoader workers.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch

from pipelines.core.errors import DataFormatError, EmptySelectionError, MissingDataError
from pipelines.core.config import layer_config
from pipelines.core.manifest import read_manifest

from .batch import FeatureBatch, PlannerInputs, PlannerTargets
from .config import FeatureConfig
from .store import CAMERA_SHAPE, FORMAT, SHARD_SUFFIX, SHARDS_DIR, STAGE, ShardReader, shard_tokens


@dataclass(frozen=True)
class FeatureSample:
    """One scene as stored: lidar (256, 256) uint8 counts; camera (256, 1024, 3) uint8 or None; status (8,)
    float32; trajectory (n, 3) float64; pdm (K, M) float32; pdm_valid bool; bev, future_bev (128, 256) uint8;
    future_anchor int; agent_states (A, 5) float32; agent_valid (A,) bool."""

    token: str
    lidar: np.ndarray
    camera: np.ndarray | None
    status: np.ndarray
    trajectory: np.ndarray
    pdm: np.ndarray
    pdm_valid: bool
    bev: np.ndarray
    future_bev: np.ndarray
    future_anchor: int
    agent_states: np.ndarray
    agent_valid: np.ndarray


class FeatureDataset(torch.utils.data.Dataset):
    """Random access to the scenes of a feature store.

    Args:
        store_dir: a `cddrive cache-features` output.
        tokens: keep only these scene tokens (e.g. a train/val split), in the given order; None = all.
        cameras: load the camera input (default: when the store has it); False skips decoding it.
    Attributes:
        tokens: the scene tokens, index order. metric_names: the PDM columns (M). num_entries: K.
        manifest: the store's manifest; features: the FeatureConfig it was built with.
    Raises:
        MissingDataError: no store / no shards; ManifestMismatchError: another format;
        EmptySelectionError: none of `tokens` is in the store.
    """

    def __init__(self, store_dir: str | Path, *, tokens: Iterable[str] | None = None, cameras: bool | None = None):
        self.store_dir = Path(store_dir)
        self.manifest = read_manifest(self.store_dir, stage=STAGE)
        self.manifest.require(source=self.store_dir, format=FORMAT,
                              fix="rebuild the store with this cddrive version (`cddrive cache-features --overwrite`)")
        dims = self.manifest.dims
        self.metric_names = tuple(dims["pdm_metric_names"])
        self.num_entries = int(dims["K"])
        self.num_poses = int(dims["n"])
        self.num_agents = int(dims["num_agents"])
        self.features = layer_config(FeatureConfig, self.manifest.config)  # what the store was built with
        self.lidar_shape = (self.features.lidar_bins, self.features.lidar_bins)
        self.bev_shape = self.features.bev_shape
        self.hist_max_per_pixel = self.features.hist_max_per_pixel
        self.has_cameras = bool(dims.get("cameras"))
        self.camera_format = dims.get("camera_format")
        self.load_cameras = self.has_cameras if cameras is None else bool(cameras)
        if self.load_cameras and not self.has_cameras:
            raise MissingDataError(f"feature store {self.store_dir} was built without cameras",
                                   fix="rebuild it with --cameras on, or load it with cameras=False")
        self.paths = sorted((self.store_dir / SHARDS_DIR).glob(f"*{SHARD_SUFFIX}"))
        if not self.paths:
            raise MissingDataError(f"feature store {self.store_dir} has no shards",
                                   fix="run `cddrive cache-features` (it may have failed on every log)")
        index: list[tuple[int, int]] = []
        names: list[str] = []
        for s, p in enumerate(self.paths):
            toks = shard_tokens(p)
            index.extend((s, r) for r in range(len(toks)))
            names.extend(toks)
        if tokens is not None:
            where = {t: i for i, t in enumerate(names)}
            wanted = list(tokens)
            missing = [t for t in wanted if t not in where]
            keep = [where[t] for t in wanted if t in where]
            if not keep:
                raise EmptySelectionError(f"none of the {len(wanted)} tokens is in {self.store_dir}",
                                          fix="build the store for the split that holds them")
            if missing:
                raise MissingDataError(f"{len(missing)} tokens are not in {self.store_dir} (e.g. {missing[:3]})",
                                       fix="rebuild the store for these scenes, or pass only tokens it holds")
            index = [index[i] for i in keep]
            names = [names[i] for i in keep]
        self._index = np.asarray(index, dtype=np.int64).reshape(-1, 2)
        self.tokens = names
        self._readers: dict[int, ShardReader] = {}

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_readers"] = {}  # memory maps are reopened in each worker
        return state

    def __len__(self) -> int:
        return len(self.tokens)

    def _reader(self, shard: int) -> ShardReader:
        reader = self._readers.get(shard)
        if reader is None:
            reader = self._readers[shard] = ShardReader(self.paths[shard])
        return reader

    def __getitem__(self, i: int) -> FeatureSample:
        s, r = (int(v) for v in self._index[i])
        rd = self._reader(s)
        camera = None
        if self.load_cameras:
            camera = self._camera(rd, r)
        return FeatureSample(
            token=rd.tokens[r],
            lidar=rd.cell("lidar", r, self.lidar_shape, np.uint8),
            camera=camera,
            status=rd.fixed("status", r),
            trajectory=rd.fixed("trajectory", r).reshape(self.num_poses, 3),
            pdm=rd.cell("pdm", r, (self.num_entries, len(self.metric_names)), np.float32),
            pdm_valid=bool(rd.pdm_valid[r]),
            bev=rd.cell("bev", r, self.bev_shape, np.uint8),
            future_bev=rd.cell("future_bev", r, self.bev_shape, np.uint8),
            future_anchor=int(rd.future_anchor[r]),
            agent_states=rd.fixed("agent_states", r).reshape(self.num_agents, 5),
            agent_valid=rd.fixed("agent_valid", r),
        )

    def inputs(self, indices: Sequence[int], cameras: bool | None = None) -> PlannerInputs:
        """The planner inputs of some scenes only (no target cells decoded): what evaluation reads.

        Args:
            indices: (B,) dataset indices; cameras: decode the camera input (None: as `load_cameras`).
        """
        cameras = self.load_cameras if cameras is None else bool(cameras)
        if cameras and not self.has_cameras:
            raise MissingDataError(f"feature store {self.store_dir} was built without cameras",
                                   fix="rebuild it with --cameras on, or use a LiDAR-only planner")
        lidar, camera, status = [], [], []
        for i in indices:
            s, r = (int(v) for v in self._index[i])
            rd = self._reader(s)
            lidar.append(rd.cell("lidar", r, self.lidar_shape, np.uint8))
            status.append(rd.fixed("status", r))
            if cameras:
                camera.append(self._camera(rd, r))
        return planner_inputs(torch.from_numpy(np.stack(lidar))[:, None],
                              torch.from_numpy(np.stack(camera)) if cameras else None,
                              torch.from_numpy(np.stack(status)), self.hist_max_per_pixel)

    def _camera(self, rd: ShardReader, r: int) -> np.ndarray:
        if self.camera_format == "jpeg":
            import io

            from PIL import Image
            blob = rd.blob("camera", r)
            if blob is None:
                raise DataFormatError(f"scene {rd.tokens[r]} in {rd.path} has no camera cell")
            with Image.open(io.BytesIO(blob)) as img:
                return np.asarray(img)
        cam = rd.cell("camera", r, CAMERA_SHAPE, np.uint8)
        if cam is None:
            raise DataFormatError(f"scene {rd.tokens[r]} in {rd.path} has no camera cell")
        return cam


@dataclass(frozen=True)
class CompactBatch:
    """A batch as stored (uint8 counts and class ids): what DataLoader workers hand to the main process, 5x
    smaller than the FeatureBatch it becomes. Shapes as in FeatureBatch; lidar (B, 1, 256, 256) uint8,
    camera (B, 256, 1024, 3) uint8 or None, bev / future_bev (B, 128, 256) uint8, trajectory float64."""

    tokens: tuple[str, ...]
    lidar: torch.Tensor
    camera: torch.Tensor | None
    status: torch.Tensor
    trajectory: torch.Tensor
    pdm: torch.Tensor
    pdm_valid: torch.Tensor
    bev: torch.Tensor
    future_bev: torch.Tensor
    future_anchor: torch.Tensor
    agent_states: torch.Tensor
    agent_valid: torch.Tensor
    hist_max_per_pixel: int = 5

    def pin_memory(self) -> "CompactBatch":
        return CompactBatch(self.tokens, *(None if v is None else v.pin_memory() for v in (
            self.lidar, self.camera, self.status, self.trajectory, self.pdm, self.pdm_valid, self.bev,
            self.future_bev, self.future_anchor, self.agent_states, self.agent_valid)), self.hist_max_per_pixel)

    def to_feature_batch(self, device: torch.device | str | None = None, non_blocking: bool = False) -> FeatureBatch:
        """The planner contract's FeatureBatch, converted on `device` (None: where the tensors are): LiDAR
        counts / hist_max -> float32 (NAVSIM's values exactly), camera / 255 -> float32 channels first,
        class ids -> int64, trajectory -> float32."""
        def mv(t: torch.Tensor) -> torch.Tensor:
            return t if device is None else t.to(device, non_blocking=non_blocking)

        inputs = planner_inputs(mv(self.lidar), None if self.camera is None else mv(self.camera), mv(self.status),
                                self.hist_max_per_pixel)
        targets = PlannerTargets(
            trajectory=mv(self.trajectory).to(torch.float32), pdm=mv(self.pdm), pdm_valid=mv(self.pdm_valid),
            bev_semantic=mv(self.bev).to(torch.int64), future_bev_semantic=mv(self.future_bev).to(torch.int64),
            future_anchor=mv(self.future_anchor), agent_states=mv(self.agent_states),
            agent_valid=mv(self.agent_valid))
        return FeatureBatch(self.tokens, inputs, targets)


def planner_inputs(lidar: torch.Tensor, camera: torch.Tensor | None, status: torch.Tensor,
                   hist_max_per_pixel: int = 5) -> PlannerInputs:
    """Stored tensors -> the planner contract's inputs (on their device): LiDAR counts / hist_max -> float32
    (NAVSIM's values exactly), camera / 255 -> float32 channels first (torchvision's ToTensor).

    Args:
        lidar: (B, 1, 256, 256) uint8 counts; camera: (B, 256, 1024, 3) uint8 RGB or None; status: (B, 8).
    """
    camera_t = None
    if camera is not None:
        camera_t = camera.permute(0, 3, 1, 2).to(torch.float32).div_(255.0).contiguous()
    return PlannerInputs(camera=camera_t, lidar=lidar.to(torch.float32).div_(float(hist_max_per_pixel)),
                         status=status.to(torch.float32))


def collate_compact(samples: Sequence[FeatureSample], hist_max_per_pixel: int = 5) -> CompactBatch:
    """Stack B samples into a CompactBatch (stored dtypes; the DataLoader workers' collate)."""
    def stack(name: str) -> torch.Tensor:
        return torch.from_numpy(np.stack([getattr(s, name) for s in samples]))

    return CompactBatch(
        tokens=tuple(s.token for s in samples), lidar=stack("lidar").unsqueeze(1),
        camera=stack("camera") if samples[0].camera is not None else None, status=stack("status"),
        trajectory=stack("trajectory"), pdm=stack("pdm"),
        pdm_valid=torch.tensor([s.pdm_valid for s in samples], dtype=torch.bool),
        bev=stack("bev"), future_bev=stack("future_bev"),
        future_anchor=torch.tensor([s.future_anchor for s in samples], dtype=torch.int64),
        agent_states=stack("agent_states"), agent_valid=stack("agent_valid"), hist_max_per_pixel=hist_max_per_pixel)


def collate_features(samples: Sequence[FeatureSample], hist_max_per_pixel: int = 5) -> FeatureBatch:
    """Stack samples into the planner contract (`FeatureBatch`): inputs float32, class ids int64.

    Args:
        samples: B samples of one store.
    Returns:
        FeatureBatch with camera (B, 3, 256, 1024) float32 in [0, 1] (None without cameras), lidar
        (B, 1, 256, 256) float32, status (B, 8), trajectory (B, n, 3) float32, pdm (B, K, M), pdm_valid (B,),
        bev_semantic / future_bev_semantic (B, 128, 256) int64, future_anchor (B,) int64, agent_states
        (B, A, 5), agent_valid (B, A).
    """
    return collate_compact(samples, hist_max_per_pixel).to_feature_batch()


class FeatureLoader:
    """Iterates a DataLoader of CompactBatch (workers decode and stack, compact tensors cross process
    boundaries) and yields FeatureBatch converted on `device` (the main process's CPU when None)."""

    def __init__(self, loader: torch.utils.data.DataLoader, device: torch.device | str | None = None):
        self.loader = loader
        self.device = device

    def __len__(self) -> int:
        return len(self.loader)

    def __iter__(self):
        non_blocking = self.device is not None and torch.device(self.device).type == "cuda"
        for compact in self.loader:
            yield compact.to_feature_batch(self.device, non_blocking=non_blocking)


def feature_loader(dataset: FeatureDataset, batch_size: int = 32, *, num_workers: int = 2, shuffle: bool = True,
                   seed: int = 0, drop_last: bool = False, device: torch.device | str | None = None,
                   **kwargs) -> FeatureLoader:
    """Batches of a FeatureDataset as FeatureBatch (seeded shuffling; extra kwargs go to the DataLoader).

    Args:
        device: where batches are converted to the contract's dtypes (e.g. "cuda": uint8 crosses the bus,
            float32 / int64 are made on the GPU; pin_memory is turned on); None converts on the CPU.
    """
    gen = torch.Generator()
    gen.manual_seed(seed)
    if num_workers > 0:
        kwargs.setdefault("persistent_workers", True)
        kwargs.setdefault("prefetch_factor", 4)
    if device is not None and torch.device(device).type == "cuda":
        kwargs.setdefault("pin_memory", True)
    collate = functools.partial(collate_compact, hist_max_per_pixel=dataset.hist_max_per_pixel)
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=shuffle, num_workers=num_workers,
                                         collate_fn=collate, generator=gen, drop_last=drop_last, **kwargs)
    return FeatureLoader(loader, device)
