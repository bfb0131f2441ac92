"""Benchmark `cddrive build-vocab`'s K-means: 100,000 trajectories, K = 256, under 60 s on 2 cores.

Trajectories: a Parquet table from `cddrive extract` (--trajectories), or (default) 100,000 plausible
synthetic ones (8 poses at 0.5 s from random initial speed, acceleration and yaw rate, 0-20 m/s).
Times, in the same process and on the same data:

  cddrive default    vocab.kmeans.fit_kmeans, algorithm "minibatch" (= WoTE's MiniBatchKMeans(K=256,
                     random_state=0, batch_size=1000)), run twice to check the result is identical;
  full (n_init=1)    vocab.kmeans with algorithm "full" (sklearn KMeans, Lloyd), which is also the
                     baseline "sklearn KMeans with default settings" (DiffusionDrive's anchor recipe);
  coverage           vocab.coverage.nearest_entries of all trajectories against the K entries.

Reports time, inertia and mean min-ADE of each. Usage:
    python benchmarks/bench_kmeans.py [--n 100000] [--k 256] [--trajectories expert.parquet] [--full-n-init 1]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vocab.coverage import nearest_entries  # noqa: E402
from vocab.kmeans import KMeansConfig, fit_kmeans  # noqa: E402


def synthetic_trajectories(n: int, num_poses: int = 8, dt: float = 0.5, seed: int = 0) -> np.ndarray:
    """(n, num_poses, 3) unicycle trajectories with random speed, acceleration and yaw rate."""
    rng = np.random.default_rng(seed)
    v0 = rng.uniform(0, 20, n)
    accel = rng.normal(0, 1.0, n)
    yaw_rate = rng.normal(0, 0.12, n) * (rng.random(n) < 0.4) + rng.normal(0, 0.02, n)
    t = dt * np.arange(1, num_poses + 1)
    v = np.maximum(v0[:, None] + accel[:, None] * t, 0.0)            # (n, T)
    heading = yaw_rate[:, None] * t                                  # (n, T)
    step = v * dt                                                    # (n, T)
    mid = heading - 0.5 * yaw_rate[:, None] * dt
    x = np.cumsum(step * np.cos(mid), axis=1)
    y = np.cumsum(step * np.sin(mid), axis=1)
    return np.stack([x, y, heading], axis=-1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--k", type=int, default=256)
    ap.add_argument("--trajectories", type=Path, default=None)
    ap.add_argument("--full-n-init", type=int, default=1)
    args = ap.parse_args()

    if args.trajectories is not None:
        from vocab.trajectories import read_trajectories
        traj = read_trajectories(args.trajectories).future[:args.n]
        source = str(args.trajectories)
    else:
        traj = synthetic_trajectories(args.n)
        source = "synthetic"
    print(f"{len(traj):,} trajectories ({source}), K = {args.k}, {os.cpu_count()} CPU cores visible")

    results = {}
    for name, cfg in (("cddrive default (minibatch, WoTE settings)", KMeansConfig(k=args.k)),
                      ("again, same seed", KMeansConfig(k=args.k)),
                      (f"full K-means (sklearn KMeans, n_init={args.full_n_init}) = baseline",
                       KMeansConfig(k=args.k, algorithm="full", n_init=args.full_n_init))):
        t0 = time.perf_counter()
        fit = fit_kmeans(traj, cfg)
        elapsed = time.perf_counter() - t0
        t1 = time.perf_counter()
        near = nearest_entries(traj, fit.centers)
        cov_s = time.perf_counter() - t1
        results[name] = (fit, elapsed)
        print(f"{name:55s} {elapsed:7.2f} s  inertia {fit.inertia:12.6g}  mean min-ADE {near.min_ade.mean():.3f} m"
              f"  p90 {np.percentile(near.min_ade, 90):.3f} m  (coverage {cov_s:.2f} s)")
    (a, ta), (b, _), (_, tf) = results.values()
    same = np.array_equal(a.centers, b.centers) and np.array_equal(a.labels, b.labels)
    print(f"deterministic for a seed: {same}")
    print(f"speed-up of the default over full K-means: {tf / ta:.1f}x")
    print(f"target: {len(traj):,} x K={args.k} < 60 s -> {'PASS' if ta < 60 else 'FAIL'} (default, {ta:.1f} s); "
          f"full: {'PASS' if tf < 60 else 'FAIL'} ({tf:.1f} s)")


if __name__ == "__main__":
    main()
