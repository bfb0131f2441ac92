"""How often the refined WTA winner is among the M anchors nearest the expert (`model.train_anchors = M`).

    python benchmarks/anchor_subset.py --checkpoint RUN --features STORE [--scenes 512] [--m 8 16 32 64]

A training pass of a trained CdDrive checkpoint (training noise, every one of the K anchors refined) over the
store's scenes; per scene the winner is the refined candidate nearest the expert (the WTA winner of the last
cascade stage) and each M is checked: the share of scenes whose winner is among the M anchors nearest the
expert. Where it is 100 %, `train_anchors = M` gives the loss of refining all K (tests/train: same loss on a
toy batch). Also prints the refiner's training cost at each M against all K, measured in the same run.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipelines.features.dataset import FeatureDataset, collate_features  # noqa: E402
from pipelines.planner.model import trajectory_distance  # noqa: E402
from pipelines.planner.planner import Planner  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--features", required=True)
    ap.add_argument("--scenes", type=int, default=512)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--m", type=int, nargs="+", default=[8, 16, 32, 64])
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.manual_seed(a.seed)
    planner = Planner.load(a.checkpoint)
    model = planner.model
    ds = FeatureDataset(a.features, cameras=None if model.cfg.use_camera else False)
    n = min(a.scenes, len(ds))
    rank = []                                                       # per scene: the winner's distance rank
    t_full = 0.0
    model.train()
    with torch.no_grad():
        for start in range(0, n, a.batch):
            b = collate_features([ds[i] for i in range(start, min(n, start + a.batch))])
            trunk = model.perception.trunk(b.inputs)
            p = model.perception.heads(trunk, with_semantic=False, with_agents=False)
            gt = b.targets.trajectory
            t0 = time.perf_counter()
            stages = model.refiner(model.vocabulary, p.dense_bev, p.agent_query, p.ego_query, status=p.status)
            t_full += time.perf_counter() - t0
            winner = trajectory_distance(stages[-1], gt[:, None]).argmin(1)                       # (B,)
            order = trajectory_distance(model.vocabulary[None], gt[:, None]).argsort(1)          # (B, K)
            rank += (order == winner[:, None]).float().argmax(1).tolist()
        k = model.vocabulary.shape[0]
        b = collate_features([ds[i] for i in range(min(n, a.batch))])
        p = model.perception.heads(model.perception.trunk(b.inputs), with_semantic=False, with_agents=False)
        cost = {}
        for m in a.m:
            ids = torch.arange(m)[None].expand(len(b.tokens), m)
            t0 = time.perf_counter()
            for _ in range(3):
                model.refiner(model.vocabulary[ids], p.dense_bev, p.agent_query, p.ego_query, anchor_ids=ids,
                              status=p.status)
            cost[m] = (time.perf_counter() - t0) / 3
    rank = np.asarray(rank)
    full = t_full / max(1, (n + a.batch - 1) // a.batch)
    print(f"{n} scenes of {a.features}, K = {k}, checkpoint {a.checkpoint}")
    print(f"{'M':>5} {'winner among the M nearest':>28} {'refiner forward':>16}")
    for m in a.m:
        print(f"{m:5d} {100 * np.mean(rank < m):27.1f}% {cost[m] * 1e3:12.0f} ms  ({cost[m] / full:.2f}x of all K)")
    print(f"all K: {full * 1e3:.0f} ms per batch of {a.batch}; the winner's rank: median {np.median(rank):.0f}, "
          f"max {rank.max()}")


if __name__ == "__main__":
    main()
