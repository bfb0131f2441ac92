"""Measurement: why a trained planner's refined set is (or is not) closer to the human than its vocabulary.

    python benchmarks/refiner_probe.py --checkpoint runs/cddrive/seed0/last.pt \
        --train-features out/synth/features/synth_train --test-features out/synth/features/synth_test

Three questions, on the expert-nearest anchor k* of every scene (nearest in the WTA metric, the L2 over the
n x 3 poses) and its residual r = tau_gt - anchor_k* (n x 3):
1. Is r predictable at all, and from what? Closed-form ridge regressions fitted on the training split, scored
   on the test split as the ADE of anchor_k* + r_hat: from the anchor alone, from the ego status (the 8 status
   features) and anchor, and from the checkpoint's ego query (what the refiner's ego attention sees) and anchor.
2. Can the refiner learn it from the features it gets? The checkpoint's perception is frozen and run once;
   a fresh refiner of the checkpoint's config is trained alone (WTA L1 over the cascade, AdamW, the same
   batch size) for --steps steps with its ego query taken from (a) the checkpoint ("ego"), (b) a learned
   linear encoding of the standardised ego status ("status"), (c) a learned encoding of r itself ("oracle":
   an upper bound on what the path can carry). Every --eval-every steps: the refined set's min-ADE on the
   test split next to the vocabulary's (the issue's bar) and the mean training loss.
The baseline of every row is the vocabulary in the same run. Writes refiner_probe.json under --out.
This is a measurement, not a test.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipelines.features.dataset import FeatureDataset  # noqa: E402
from pipelines.planner.losses import wta_l1  # noqa: E402
from pipelines.planner.model import trajectory_distance  # noqa: E402
from pipelines.planner.planner import Planner  # noqa: E402
from pipelines.planner.refiner import Refiner  # noqa: E402
from pipelines.train.validation import ade  # noqa: E402


def frozen_features(planner: Planner, store: str, batch: int = 32) -> dict[str, torch.Tensor]:
    """Perception outputs the refiner reads, with the status and the expert trajectory, of every scene."""
    ds = FeatureDataset(store, cameras=planner.uses_camera)
    parts: dict[str, list[torch.Tensor]] = {k: [] for k in ("dense", "agent_q", "ego_q", "status", "gt")}
    model = planner.model.eval()
    for s in range(0, len(ds), batch):
        idx = list(range(s, min(len(ds), s + batch)))
        inputs = ds.inputs(idx)
        with torch.no_grad():
            p = model.perception(inputs, with_semantic=False)
        parts["dense"].append(p.dense_bev)
        parts["agent_q"].append(p.agent_query)
        parts["ego_q"].append(p.ego_query)
        parts["status"].append(inputs.status)
        parts["gt"].append(torch.from_numpy(np.stack([ds[i].trajectory for i in idx])).float())
    return {k: torch.cat(v) for k, v in parts.items()}


def nearest(vocab: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """(K, n, 3), (B, n, 3) -> (B,) index of the expert-nearest anchor (the WTA metric)."""
    return trajectory_distance(vocab[None], gt[:, None]).argmin(1)


def ridge_ade(x_tr: np.ndarray, x_te: np.ndarray, tr: dict, te: dict, vocab: torch.Tensor, lam: float) -> float:
    """Test ADE of anchor_k* + the ridge prediction of the residual from features x (B, F)."""
    v = vocab.double().numpy()
    k_tr, k_te = nearest(vocab, tr["gt"]).numpy(), nearest(vocab, te["gt"]).numpy()
    r = (tr["gt"].double().numpy() - v[k_tr]).reshape(len(k_tr), -1)
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
    a_tr = np.c_[(x_tr - mu) / sd, np.ones(len(x_tr))]
    a_te = np.c_[(x_te - mu) / sd, np.ones(len(x_te))]
    w = np.linalg.solve(a_tr.T @ a_tr + lam * np.eye(a_tr.shape[1]), a_tr.T @ r)
    pred = torch.from_numpy(v[k_te] + (a_te @ w).reshape(-1, *v.shape[1:]))
    return float(ade(pred[:, None], te["gt"].double()).mean())


def train_refiner(planner: Planner, tr: dict, te: dict, source: str, steps: int, batch: int, lr: float,
                  eval_every: int, seed: int) -> list[dict[str, float]]:
    """A fresh refiner on frozen features; rows of (step, mean loss, test refined min-ADE)."""
    torch.manual_seed(seed)
    cfg = planner.cfg
    vocab = planner.model.vocabulary
    ref = Refiner(cfg)
    mu, sd = tr["status"].mean(0), tr["status"].std(0) + 1e-3
    encode = torch.nn.Linear(8 if source == "status" else vocab[0].numel(), cfg.d_model)
    params = list(ref.parameters()) + (list(encode.parameters()) if source != "ego" else [])
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.01)

    def ego(d: dict, idx) -> torch.Tensor:
        if source == "ego":
            return d["ego_q"][idx]
        if source == "status":
            return encode((d["status"][idx] - mu) / sd)[:, None]
        gt = d["gt"][idx]
        return encode((gt - vocab[nearest(vocab, gt)]).flatten(1) * 5.0)[:, None]

    def evaluate() -> float:
        ref.eval()
        out = []
        with torch.no_grad():
            for s in range(0, len(te["gt"]), 32):
                sl = slice(s, s + 32)
                stages = ref(vocab, te["dense"][sl], te["agent_q"][sl], ego(te, sl))
                out.append(ade(stages[-1], te["gt"][sl]).min(1).values)
        ref.train()
        return float(torch.cat(out).mean())

    rows, losses, t0 = [], [], time.perf_counter()
    gen = torch.Generator().manual_seed(seed)
    for step in range(1, steps + 1):
        idx = torch.randint(0, len(tr["gt"]), (batch,), generator=gen)
        stages = ref(vocab, tr["dense"][idx], tr["agent_q"][idx], ego(tr, idx))
        loss = wta_l1(stages, vocab, tr["gt"][idx], cfg.wta_winner)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 5.0)
        opt.step()
        losses.append(float(loss.detach()))
        if step % eval_every == 0 or step == steps:
            rows.append({"step": step, "loss": float(np.mean(losses[-eval_every:])), "min_ade_refined": evaluate(),
                         "seconds": time.perf_counter() - t0})
            print(f"  {source:7s} step {step:5d}  loss {rows[-1]['loss']:.4f}  refined min-ADE "
                  f"{rows[-1]['min_ade_refined']:.4f} m  ({rows[-1]['seconds']:.0f} s)", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--train-features", required=True)
    ap.add_argument("--test-features", required=True)
    ap.add_argument("--sources", nargs="+", default=["oracle", "ego", "status"], choices=["oracle", "ego", "status"])
    ap.add_argument("--steps", type=int, default=600, help="refiner steps per source (a synth-small run: ~600)")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--eval-every", type=int, default=200)
    ap.add_argument("--ridge", type=float, default=0.1, help="ridge penalty on standardised features")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/refiner_probe")
    ap.add_argument("--model", nargs="*", default=[], metavar="KEY=VALUE",
                    help="overrides of the trained refiner's config (JSON values), e.g. anchor_pose_encoding=true")
    a = ap.parse_args()
    torch.set_num_threads(1)
    planner = Planner.load(a.checkpoint)
    over = {k: json.loads(v) for k, v in (item.split("=", 1) for item in a.model)}
    planner.cfg = dataclasses.replace(planner.cfg, refiner_dropout=0.0, **over)
    tr, te = frozen_features(planner, a.train_features), frozen_features(planner, a.test_features)
    vocab = planner.model.vocabulary
    k_tr, k_te = nearest(vocab, tr["gt"]), nearest(vocab, te["gt"])
    anchors_tr, anchors_te = vocab[k_tr].flatten(1).numpy(), vocab[k_te].flatten(1).numpy()
    result: dict = {"checkpoint": a.checkpoint, "train_scenes": len(tr["gt"]), "test_scenes": len(te["gt"]),
                    "vocab_min_ade": float(ade(vocab[None], te["gt"]).min(1).values.mean()),
                    "nearest_anchor_ade": float(ade(vocab[k_te][:, None], te["gt"]).mean())}
    result["ridge_ade"] = {
        "anchor": ridge_ade(anchors_tr, anchors_te, tr, te, vocab, a.ridge),
        "status+anchor": ridge_ade(np.c_[tr["status"].numpy(), anchors_tr], np.c_[te["status"].numpy(), anchors_te],
                                   tr, te, vocab, a.ridge),
        "ego_query+anchor": ridge_ade(np.c_[tr["ego_q"][:, 0].numpy(), anchors_tr],
                                      np.c_[te["ego_q"][:, 0].numpy(), anchors_te], tr, te, vocab, a.ridge)}
    print(f"test scenes {result['test_scenes']}: vocabulary min-ADE {result['vocab_min_ade']:.4f} m; "
          f"ADE of the expert-nearest anchor {result['nearest_anchor_ade']:.4f} m")
    for name, v in result["ridge_ade"].items():
        print(f"  + ridge residual from {name:17s} -> {v:.4f} m")
    result["refiner"] = {}
    for source in a.sources:
        print(f"refiner alone, ego query from {source} ({a.steps} steps of {a.batch}, lr {a.lr}):")
        result["refiner"][source] = train_refiner(planner, tr, te, source, a.steps, a.batch, a.lr, a.eval_every, a.seed)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "refiner_probe.json").write_text(json.dumps(result, indent=2))
    print(f"wrote {out / 'refiner_probe.json'}")


if __name__ == "__main__":
    main()
