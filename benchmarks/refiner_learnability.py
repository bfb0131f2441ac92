"""Measurement: how many optimiser steps the refiner needs to learn a residual that the ego state determines.

    python benchmarks/refiner_learnability.py --steps 600 --batch 64 --lr 2e-3
    python benchmarks/refiner_learnability.py --head mlp          # the same task for a plain MLP head
    python benchmarks/refiner_learnability.py --model refiner='"regression"'

A controlled task with no data and no perception, so that only the refiner's own learning speed is measured:
unicycle futures (8 poses at 2 Hz) of a random speed, acceleration and yaw rate; an 8-value "status" holding
those three (scaled) and five noise values; the vocabulary = K-means (K = 256) of 20,000 of them. The refiner
of `--preset` (cddrive-cpu by default; `--model KEY=VALUE` overrides fields) is trained alone under the
training loss (WTA L1 over the cascade, the `train_anchors` nearest anchors refined), its ego query and
ego-status key a learned linear encoding of the standardised status; the BEV and the agent queries are zeros.
`--head mlp` replaces it with an MLP on (status, anchor) -> residual, the easiest head for this task.

Every `--eval-every` steps: min-ADE of the refined set (the test-time DDIM chain over all K anchors) on 1,024
held-out futures, beside the vocabulary's, and their ratio (the planner issue's bar is <= 0.85 on real
scenes). Writes refiner_learnability.json under --out. This is a measurement, not a test.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from sklearn.cluster import KMeans

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipelines.planner.config import PlannerConfig  # noqa: E402
from pipelines.planner.losses import wta_l1  # noqa: E402
from pipelines.planner.model import trajectory_distance  # noqa: E402
from pipelines.planner.refiner import Refiner  # noqa: E402
from pipelines.train.presets import preset  # noqa: E402


def unicycle_futures(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n futures (n, 8, 3) local (x, y, heading) at t = 0.5 .. 4 s, and their status (n, 8)."""
    v = rng.uniform(0, 14, n)
    acc = rng.uniform(-2, 2, n)
    w = rng.uniform(-0.25, 0.25, n) * (v > 1)
    t = np.arange(1, 9) * 0.5
    speed = np.clip(v[:, None] + acc[:, None] * t, 0, None)                  # (n, 8)
    heading = w[:, None] * t
    x = np.cumsum(speed * 0.5 * np.cos(heading), 1)
    y = np.cumsum(speed * 0.5 * np.sin(heading), 1)
    status = np.concatenate([np.stack([v, acc, 10 * w], 1), rng.normal(size=(n, 5))], 1)
    return np.stack([x, y, heading], -1).astype(np.float32), status.astype(np.float32)


def model_config(name: str, overrides: list[str]) -> PlannerConfig:
    values = {k: v for k, v in preset(name)["model"].items() if k != "kind"}
    for item in overrides:
        key, _, text = item.partition("=")
        values[key] = ast.literal_eval(text)
    fields = {f.name for f in dataclasses.fields(PlannerConfig)}
    return PlannerConfig(**{k: v for k, v in values.items() if k in fields})


class Probe(torch.nn.Module):
    """The refiner (or an MLP head) on a learned encoding of the status."""

    def __init__(self, cfg: PlannerConfig, head: str, mu: torch.Tensor, sd: torch.Tensor):
        super().__init__()
        self.head, self.d = head, cfg.d_model
        self.register_buffer("mu", mu)
        self.register_buffer("sd", sd)
        self.refiner = Refiner(cfg) if head == "refiner" else None
        self.ego = torch.nn.Linear(8, cfg.d_model)
        self.status = torch.nn.Linear(8, cfg.d_model)
        self.mlp = torch.nn.Sequential(torch.nn.Linear(8 + 24, 256), torch.nn.ReLU(), torch.nn.Linear(256, 256),
                                       torch.nn.ReLU(), torch.nn.Linear(256, 24)) if head == "mlp" else None

    def forward(self, status: torch.Tensor, anchors: torch.Tensor, ids: torch.Tensor | None) -> list[torch.Tensor]:
        """status (B, 8), anchors (K, n, 3) or (B, K, n, 3) -> cascade stages (B, K, n, 3)."""
        b, z = status.shape[0], (status - self.mu) / self.sd
        if self.mlp is not None:
            a = anchors if anchors.dim() == 4 else anchors[None].expand(b, -1, -1, -1)
            x = torch.cat([z[:, None].expand(-1, a.shape[1], -1), a.flatten(-2) / 10], -1)
            return [a + self.mlp(x).view(a.shape)]
        dense = torch.zeros(b, self.d, 8, 8)
        agents = torch.zeros(b, 1, self.d)
        return self.refiner(anchors, dense, agents, self.ego(z)[:, None], anchor_ids=ids, status=self.status(z))


def min_ade(candidates: torch.Tensor, gt: torch.Tensor) -> float:
    """candidates (B, K, n, 3) or (K, n, 3), gt (B, n, 3) -> mean over B of the min over K of the ADE."""
    c = candidates if candidates.dim() == 4 else candidates[None]
    return float((c[..., :2] - gt[:, None, :, :2]).norm(dim=-1).mean(-1).min(1).values.mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="cddrive-cpu")
    ap.add_argument("--model", nargs="*", default=[], metavar="KEY=VALUE", help="PlannerConfig overrides")
    ap.add_argument("--head", choices=["refiner", "mlp"], default="refiner")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--eval-every", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/refiner_learnability")
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    cfg = model_config(args.preset, args.model)
    train, status = unicycle_futures(40_000, rng)
    test, test_status = unicycle_futures(1_024, rng)
    km = KMeans(cfg.vocab_size, n_init=1, random_state=0).fit(train[:20_000].reshape(20_000, -1))
    vocab = torch.from_numpy(km.cluster_centers_.reshape(cfg.vocab_size, cfg.num_poses, 3).astype(np.float32))
    train, status, test, test_status = map(torch.from_numpy, (train, status, test, test_status))
    probe = Probe(cfg, args.head, status.mean(0), status.std(0))
    opt = torch.optim.AdamW(probe.parameters(), lr=args.lr, weight_decay=1e-4)
    m = cfg.train_anchors or cfg.vocab_size
    vocab_ade = min_ade(vocab, test)
    rows, losses, t0 = [], [], time.time()
    for step in range(1, args.steps + 1):
        i = torch.randint(0, len(train), (args.batch,))
        gt = train[i]
        ids = trajectory_distance(vocab[None], gt[:, None]).topk(m, dim=1, largest=False).indices   # (B, M)
        loss = wta_l1(probe(status[i], vocab[ids], ids), vocab[ids], gt)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
        if step % args.eval_every == 0 or step == args.steps:
            probe.eval()
            with torch.no_grad():
                refined = min_ade(probe(test_status, vocab, None)[-1], test)
            probe.train()
            rows.append({"step": step, "loss": float(np.mean(losses[-args.eval_every:])), "vocab_min_ade": vocab_ade,
                         "refined_min_ade": refined, "ratio": refined / vocab_ade, "seconds": time.time() - t0})
            print(f"step {step:5d}  loss {rows[-1]['loss']:.4f}  min-ADE vocab {vocab_ade:.4f}  refined {refined:.4f}"
                  f"  ratio {refined / vocab_ade:.3f}  ({rows[-1]['seconds']:.0f} s)", flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "refiner_learnability.json").write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
