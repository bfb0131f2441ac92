"""Online PDM targets for refined candidates (sim_targets = "vocab+refined"; beyond the paper).

WoTE and CdDrive train the scorer on the vocabulary's offline targets only and then score refined
candidates at test time (WoTE issue #27, "train-test mismatch"). Our scorer (pipelines.pdm) scores 256
candidates in ~60 ms on one core, so training can score every batch's refined candidates for real: a pool of
CPU processes, each holding the metric cache open, scores scene b's refined candidates (S, n, 3) exactly as
`cache-metrics` scored the vocabulary (`score_trajectories`, EP normalised against PDM-Closed, human filter
off), while the model runs the world model on them; the sim heads then learn on all candidates.
A scene missing from the metric cache (or failing to score) is counted and masked out of the loss.
"""
from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing as mp
import os
from dataclasses import dataclass

import numpy as np
import torch

logger = logging.getLogger(__name__)

_STORE = None
_CFG = None


def _init_worker(cache_dir: str, version: str) -> None:
    global _STORE, _CFG
    torch.set_num_threads(1)
    from ..pdm.config import get_config
    from ..pdm.store import MetricCacheStore
    _STORE = MetricCacheStore(cache_dir, version)
    _CFG = get_config(version)


def _score(token: str, poses: np.ndarray, interval_s: float, metric_names: tuple[str, ...]) -> np.ndarray | None:
    """(S, n, 3) local poses -> (S, M) sub-scores in metric_names order, or None (scene not in the cache)."""
    from ..pdm.scorer import score_trajectories
    if token not in _STORE:
        return None
    sub = score_trajectories(_STORE.load(token), poses.astype(np.float64), interval_s, _CFG, human_filter=False)
    cols = sub.as_dict()
    return np.stack([np.asarray(cols[name], dtype=np.float32) for name in metric_names], axis=1)


@dataclass
class PendingTargets:
    futures: list[cf.Future]
    shape: tuple[int, int, int]

    def result(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Wait: (targets (B, S, M) float32, valid (B, S) bool)."""
        b, s, m = self.shape
        out = np.zeros((b, s, m), np.float32)
        valid = np.zeros((b, s), bool)
        for i, fut in enumerate(self.futures):
            try:
                r = fut.result()
            except Exception as exc:  # noqa: BLE001 - a failed scene is masked, not fatal
                logger.warning("online scoring failed: %s", exc)
                r = None
            if r is not None:
                out[i], valid[i] = r, True
        return torch.from_numpy(out), torch.from_numpy(valid)


class OnlineScorer:
    """A process pool scoring refined candidates against the metric cache."""

    def __init__(self, cache_dir: str, version: str, metric_names: tuple[str, ...], interval_s: float,
                 workers: int = 0):
        from ..pdm.store import MetricCacheStore
        MetricCacheStore(cache_dir, version)  # fail here, with a clear error, if the cache is missing / of another version
        self.metric_names = tuple(metric_names)
        self.interval_s = interval_s
        n = workers or max(1, (os.cpu_count() or 1))
        ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
        self.pool = cf.ProcessPoolExecutor(n, mp_context=ctx, initializer=_init_worker, initargs=(cache_dir, version))
        self.missing = 0

    def submit(self, tokens: tuple[str, ...], poses: torch.Tensor) -> PendingTargets:
        """Start scoring: tokens (B,), poses (B, S, n, 3) -> a handle whose result() waits."""
        arr = poses.detach().float().cpu().numpy()
        futs = [self.pool.submit(_score, t, arr[i], self.interval_s, self.metric_names) for i, t in enumerate(tokens)]
        return PendingTargets(futs, (arr.shape[0], arr.shape[1], len(self.metric_names)))

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)
