"""K-means over expert trajectories: the trajectory vocabulary.

Reproduces WoTE's `scripts/miscs/k_means_trajs.py` (navsim-data.md 6.1): each (n, 3) trajectory is
flattened to a 3n-vector (x0, y0, h0, x1, y1, h1, ...) and clustered with scikit-learn's
`MiniBatchKMeans(n_clusters=256, random_state=0, batch_size=1000)`; the centres, reshaped to (K, n, 3),
are the vocabulary. DiffusionDrive's anchors use plain `KMeans` on (x, y) only (6.3); both are offered.

Feature space: (x m, y m, heading_weight * heading rad) per pose, flattened. WoTE clusters unnormalised
values, i.e. `heading_weight = 1.0` (the default here), so one radian weighs as much as one metre and
heading hardly influences the clusters. `heading_weight = 0` clusters on (x, y) only (DiffusionDrive's
space); the entries' headings are then the mean heading of each cluster's members. Centres are mapped
back to (x, y, heading) by dividing the heading channel by the weight.

Determinism: scikit-learn's K-means is seeded by `seed` (its `random_state`); for a fixed seed, data
and thread count the result is the same on every run (tests check it).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from pipelines.core.errors import ConfigError, InvalidTrajectoryError

logger = logging.getLogger(__name__)

ALGORITHMS = ("minibatch", "full")


@dataclass(frozen=True)
class KMeansConfig:
    """K-means settings (defaults = WoTE's vocabulary recipe).

    k: number of vocabulary entries K.
    algorithm: "minibatch" (sklearn MiniBatchKMeans, WoTE) or "full" (sklearn KMeans, Lloyd).
    seed: sklearn `random_state`.
    n_init: k-means++ restarts; None = sklearn's "auto" (1 for k-means++ initialisation).
    batch_size: mini-batch size (WoTE: 1000); ignored by "full".
    max_iter: iteration cap; None = sklearn's default (100 mini-batch epochs, 300 Lloyd iterations).
    heading_weight: multiplier of heading (rad) against x, y (m) in the feature space; WoTE: 1.0.
    """

    k: int = 256
    algorithm: str = "minibatch"
    seed: int = 0
    n_init: int | None = None
    batch_size: int = 1000
    max_iter: int | None = None
    heading_weight: float = 1.0

    def __post_init__(self) -> None:
        if self.k < 1:
            raise ConfigError(f"k = {self.k}", expected="K >= 1 vocabulary entries")
        if self.algorithm not in ALGORITHMS:
            raise ConfigError(f"algorithm = {self.algorithm!r}", expected=f"one of {ALGORITHMS}")
        if self.n_init is not None and self.n_init < 1:
            raise ConfigError(f"n_init = {self.n_init}", expected="None (sklearn 'auto') or >= 1")
        if self.batch_size < 1:
            raise ConfigError(f"batch_size = {self.batch_size}", expected=">= 1")
        if self.max_iter is not None and self.max_iter < 1:
            raise ConfigError(f"max_iter = {self.max_iter}", expected="None or >= 1")
        if not (self.heading_weight >= 0 and np.isfinite(self.heading_weight)):
            raise ConfigError(f"heading_weight = {self.heading_weight}", expected="a finite number >= 0")


@dataclass(frozen=True, eq=False)
class KMeansResult:
    """A fitted vocabulary.

    centers: (K, n, 3) float64 entries (x m, y m, heading rad) in the ego frame.
    labels: (N,) int64 entry of each input trajectory.
    inertia: sum of squared feature-space distances of the inputs to their centre (m^2).
    n_iter: iterations (Lloyd) or mini-batch steps run. elapsed_s: fit time.
    """

    centers: np.ndarray
    labels: np.ndarray
    inertia: float
    n_iter: int
    elapsed_s: float


def trajectory_features(trajectories: np.ndarray, heading_weight: float = 1.0) -> np.ndarray:
    """The K-means feature vectors of trajectories.

    Args:
        trajectories: (N, n, 3) (x, y, heading).
        heading_weight: weight of heading; 0 drops the heading channel.
    Returns:
        (N, 3n) [x0, y0, w*h0, x1, ...], or (N, 2n) [x0, y0, x1, y1, ...] when heading_weight == 0.
    """
    traj = np.asarray(trajectories, dtype=np.float64)
    if heading_weight == 0:
        return traj[..., :2].reshape(traj.shape[0], -1)  # (N, 2n)
    scaled = traj * np.array([1.0, 1.0, heading_weight])
    return scaled.reshape(traj.shape[0], -1)  # (N, 3n)


def features_to_trajectories(features: np.ndarray, num_poses: int, heading_weight: float = 1.0) -> np.ndarray:
    """Inverse of `trajectory_features` (heading set to 0 when the weight is 0).

    Args:
        features: (K, 3n) or, for heading_weight == 0, (K, 2n).
    Returns:
        (K, n, 3).
    """
    f = np.asarray(features, dtype=np.float64)
    if heading_weight == 0:
        xy = f.reshape(f.shape[0], num_poses, 2)
        return np.concatenate([xy, np.zeros((f.shape[0], num_poses, 1))], axis=-1)
    out = f.reshape(f.shape[0], num_poses, 3).copy()
    out[..., 2] /= heading_weight
    return out


def fit_kmeans(trajectories: np.ndarray, config: KMeansConfig = KMeansConfig()) -> KMeansResult:
    """Cluster trajectories into K vocabulary entries.

    Args:
        trajectories: (N, n, 3) expert trajectories (x, y, heading), N >= K.
        config: the K-means settings.
    Returns:
        The fitted entries (K, n, 3), labels (N,) and inertia.
    Raises:
        ConfigError: K larger than the number of trajectories.
        InvalidTrajectoryError: mis-shaped or non-finite input.
    """
    from sklearn.cluster import KMeans, MiniBatchKMeans  # heavy import, only when clustering

    traj = np.asarray(trajectories, dtype=np.float64)
    if traj.ndim != 3 or traj.shape[2] != 3 or traj.shape[1] < 1:
        raise InvalidTrajectoryError(f"trajectories of shape {traj.shape}", expected="(N, n, 3) (x, y, heading)")
    if not np.isfinite(traj).all():
        row = int(np.flatnonzero(~np.isfinite(traj.reshape(len(traj), -1)).all(axis=1))[0])
        raise InvalidTrajectoryError(f"trajectory {row} holds NaN/inf", expected="finite poses")
    n_traj, num_poses = traj.shape[0], traj.shape[1]
    if config.k > n_traj:
        raise ConfigError(f"K = {config.k} vocabulary entries requested but there are only {n_traj} trajectories",
                          expected=f"K <= {n_traj}",
                          fix=f"pass --k {n_traj} or less, or extract more scenes (a larger split)")
    features = trajectory_features(traj, config.heading_weight)  # (N, D)
    n_init = "auto" if config.n_init is None else config.n_init
    if config.algorithm == "minibatch":
        model = MiniBatchKMeans(n_clusters=config.k, random_state=config.seed, batch_size=config.batch_size,
                                n_init=n_init, max_iter=config.max_iter or 100)
    else:
        model = KMeans(n_clusters=config.k, random_state=config.seed, n_init=n_init,
                       max_iter=config.max_iter or 300)
    t0 = time.perf_counter()
    model.fit(features)
    elapsed = time.perf_counter() - t0
    labels = np.asarray(model.labels_, dtype=np.int64)
    centers = features_to_trajectories(model.cluster_centers_, num_poses, config.heading_weight)  # (K, n, 3)
    if config.heading_weight == 0:
        counts = np.bincount(labels, minlength=config.k)  # (K,)
        for j in range(num_poses):  # n is small (8): a loop over poses, not scenes
            sums = np.bincount(labels, weights=traj[:, j, 2], minlength=config.k)
            centers[:, j, 2] = np.where(counts > 0, sums / np.maximum(counts, 1), 0.0)
    n_empty = config.k - len(np.unique(labels))
    if n_empty:
        logger.warning("k-means: %d of %d entries have no member (the data has fewer distinct trajectories?)",
                       n_empty, config.k)
    logger.info("k-means (%s, K=%d, seed=%d): %d trajectories in %.2f s, inertia %.4g", config.algorithm, config.k,
                config.seed, n_traj, elapsed, model.inertia_)
    return KMeansResult(centers=centers, labels=labels, inertia=float(model.inertia_),
                        n_iter=int(getattr(model, "n_steps_", None) or model.n_iter_), elapsed_s=elapsed)


__all__ = ["KMeansConfig", "KMeansResult", "fit_kmeans", "trajectory_features", "features_to_trajectories",
           "ALGORITHMS"]
