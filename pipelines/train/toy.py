"""A deterministic, learnable toy task in the feature store's exact format (tests, benchmarks, smoke runs).

Scene i (seeded): ego speed v in [2, 14] m/s and a yaw rate w in [-0.25, 0.25] rad/s; the expert drives the
constant-turn-rate arc for 8 x 0.5 s. The status vector carries the command (left / straight / right from
w) and the velocity, so the trajectory is a function of the inputs; the LiDAR histogram paints the arc as
a band so perception sees it too. The vocabulary is a grid of such arcs. PDM targets are smooth functions of
a candidate's distance to the expert (NC, DAC 1 near it, 0 far; EP its progress ratio), the BEV maps mark the
arc's cells, and agents sit at seeded positions. Everything follows pipelines/features/batch.py's contract.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch.utils.data import Dataset

from ..features.batch import FeatureBatch, PlannerInputs, PlannerTargets
from .data import TrainData, collate_batches, vocabulary_hash


def arcs(v: np.ndarray, w: np.ndarray, n: int = 8, dt: float = 0.5) -> np.ndarray:
    """Constant speed / yaw-rate arcs: v, w (N,) -> (N, n, 3) poses at dt .. n dt."""
    t = dt * np.arange(1, n + 1)[None]                          # (1, n)
    h = w[:, None] * t
    safe = np.where(np.abs(w) < 1e-6, 1.0, w)[:, None]
    x = np.where(np.abs(w[:, None]) < 1e-6, v[:, None] * t, v[:, None] * np.sin(h) / safe)
    y = np.where(np.abs(w[:, None]) < 1e-6, 0.0, v[:, None] * (1 - np.cos(h)) / safe)
    return np.stack([x, y, h], axis=-1).astype(np.float32)


def toy_vocabulary(k: int) -> np.ndarray:
    """(k, 8, 3): a speed x yaw-rate grid of arcs (k = a * b)."""
    a = int(math.sqrt(k))
    while k % a:
        a -= 1
    v, w = np.meshgrid(np.linspace(1.0, 15.0, k // a), np.linspace(-0.3, 0.3, a), indexing="ij")
    return arcs(v.ravel(), w.ravel())


class ToyDataset(Dataset):
    """n scenes; item i is a FeatureBatch of batch size 1."""

    def __init__(self, n: int, vocabulary: np.ndarray, num_metrics: int = 5, seed: int = 0, camera: bool = False,
                 offset: int = 0):
        self.n, self.vocab, self.m, self.seed, self.camera, self.offset = n, vocabulary, num_metrics, seed, camera, offset

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> FeatureBatch:
        rng = np.random.default_rng([self.seed, self.offset + i])
        v, w = rng.uniform(2.0, 14.0), rng.uniform(-0.25, 0.25)
        traj = arcs(np.array([v]), np.array([w]))[0]                                  # (8, 3)
        cmd = 0 if w > 0.08 else (2 if w < -0.08 else 1)
        status = np.zeros(8, np.float32)
        status[cmd] = 1.0
        status[4] = v
        lidar = np.zeros((256, 256), np.float32)
        dense = arcs(np.array([v]), np.array([w]), n=32, dt=0.125)[0]
        rows = np.clip(((dense[:, 0] + 32) / 0.25).astype(int), 0, 255)
        cols = np.clip(((dense[:, 1] + 32) / 0.25).astype(int), 0, 255)
        for dr in (-1, 0, 1):
            lidar[np.clip(rows + dr, 0, 255), cols] = 1.0
        d = np.linalg.norm((self.vocab - traj[None]).reshape(len(self.vocab), -1), axis=1)   # (K,)
        near = np.exp(-d / 6.0)
        pdm = np.stack([np.clip(near * 1.5, 0, 1) if j % 2 == 0 else (near > 0.3).astype(np.float32)
                        for j in range(self.m)], axis=1).astype(np.float32)           # (K, M)
        bev = np.zeros((128, 256), np.int64)
        fr = ((dense[:, 0]) / 0.25).astype(int)
        ok = (fr >= 0) & (fr < 128)
        bev[fr[ok], np.clip(cols[ok], 0, 255)] = 3
        anchor = int(rng.integers(len(self.vocab)))
        agents = np.zeros((30, 5), np.float32)
        na = int(rng.integers(0, 6))
        agents[:na, :2] = rng.uniform(-20, 20, (na, 2))
        agents[:na, 3:] = (4.5, 2.0)
        valid = np.zeros(30, bool)
        valid[:na] = True
        cam = torch.full((1, 3, 256, 1024), float(v) / 14.0) if self.camera else None
        inputs = PlannerInputs(cam, torch.from_numpy(lidar)[None, None], torch.from_numpy(status)[None])
        targets = PlannerTargets(torch.from_numpy(traj)[None], torch.from_numpy(pdm)[None], torch.ones(1, dtype=torch.bool),
                                 torch.from_numpy(bev)[None], torch.from_numpy(bev)[None], torch.tensor([anchor]),
                                 torch.from_numpy(agents)[None], torch.from_numpy(valid)[None])
        return FeatureBatch((f"toy{self.offset + i:06d}",), inputs, targets)


TOY_METRICS = ("no_at_fault_collisions", "drivable_area_compliance", "ego_progress",
               "time_to_collision_within_bound", "comfort")


def toy_data(n_train: int = 64, n_val: int = 16, k: int = 16, seed: int = 0, camera: bool = False) -> TrainData:
    """TrainData of the toy task (v1-like metric names; validation scenes are disjoint from training)."""
    vocab = toy_vocabulary(k)
    train = ToyDataset(n_train, vocab, len(TOY_METRICS), seed, camera)
    val = ToyDataset(n_val, vocab, len(TOY_METRICS), seed, camera, offset=n_train) if n_val else None
    return TrainData(train, val, collate_batches, vocab, TOY_METRICS, "v1", 0.5, camera,
                     {"vocabulary": vocabulary_hash(vocab), "toy": f"{n_train}/{n_val}/{k}/{seed}"})


#: the smallest CdDrive that still has every part (tests, CLI smoke runs): a ~64 px LiDAR grid, 2 x 2 tokens
TINY_MODEL = {"use_camera": False, "resnet_width": 8, "resnet_layers": [1, 1, 1, 1], "lidar_scale": 4,
              "bev_grid": 2, "lidar_anchors": [2, 2], "img_anchors": [2, 8], "camera_scale": 8, "d_model": 32,
              "n_heads": 4, "d_ffn": 64, "tf_layers": 1, "fpn_channels": 8, "wm_ffn": 64, "score_hidden": 16,
              "traj_enc_layers": 1, "wm_layers": 1, "gpt_layers": 1, "gpt_dropout": 0.0, "refiner_dropout": 0.0,
              "wm_dropout": 0.0, "bev_semantic_stride": 4, "scorer_train_vocab": 8, "scorer_train_refined": 8, "norm_x_m": [-1.0, 40.0],
              "norm_y_m": [-15.0, 15.0]}


def tiny_train_overrides(**train: object) -> dict:
    """Train-config overrides of a tiny, fast run on the toy task (merge over a preset)."""
    base = {"preset": "tiny", "epochs": 2, "batch_size": 8, "lr": 2e-3, "warmup_epochs": 0.0, "num_workers": 0,
            "log_every_steps": 1, "plot_every_epochs": 0, "grad_clip_norm": 5.0, "model": dict(TINY_MODEL)}
    base.update(train)
    return base
