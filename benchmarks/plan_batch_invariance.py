"""Where the batch changes a trained planner's plans, and what planning one scene per forward costs.

    OMP_NUM_THREADS=1 python benchmarks/plan_batch_invariance.py --checkpoint RUN/last.pt --features STORE \
        [--scenes 64] [--batch-sizes 1 7 32] [--device cpu]

Plans the store's first scenes through `PlannerAgent` (what `cddrive eval` and the NAVSIM adapter run) at each
batch size, one scene per forward (the default) and with `batched_forward`, in this one process. Against batch
1 it prints, per mode and batch size: the max |difference| of the selected trajectories (m), how many scenes
differ at all and how many by more than 1 mm, the max |difference| of the decision scores and of the
candidates, how many selections changed; then the smallest gap between a scene's two best decision scores
(how near a tie the scorer's argmax is), and the seconds per scene of each run (the ratio is the cost).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipelines.evaluate.agents import PlannerAgent, SceneBatch  # noqa: E402
from pipelines.evaluate.sources import load_planner, open_feature_source, resolve_device  # noqa: E402
from pipelines.planner.output import concat_outputs  # noqa: E402


def plan_all(agent: PlannerAgent, features, tokens: list[str], batch_size: int):
    """(PlanOutput of every scene, seconds per scene) planning `tokens` in batches of `batch_size`."""
    outs, seconds = [], 0.0
    for s in range(0, len(tokens), batch_size):
        chunk = tokens[s:s + batch_size]
        inputs = features.inputs(chunk, cameras=agent.uses_camera)
        t0 = time.perf_counter()
        outs.append(agent.plan(SceneBatch(tuple(chunk), None, inputs)))
        seconds += time.perf_counter() - t0
    return concat_outputs(outs), seconds / len(tokens)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True, type=Path)
    ap.add_argument("--features", required=True, type=Path)
    ap.add_argument("--scenes", type=int, default=64)
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 7, 32])
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    device = resolve_device(args.device)
    planner = load_planner(args.checkpoint, device)
    features = open_feature_source(args.features)
    tokens = list(features.tokens())[:args.scenes]
    sizes = sorted(set(args.batch_sizes) | {1})
    print(f"{len(tokens)} scenes, {planner.kind} ({planner.preset}), {device}, {torch.get_num_threads()} torch threads")
    print(f"{'mode':<12}{'batch':>6}{'max |dtraj| m':>15}{'differ':>8}{'> 1 mm':>8}{'max |dscore|':>14}"
          f"{'max |dcand|':>13}{'flips':>7}{'ms/scene':>10}")
    for batched in (False, True):
        agent = PlannerAgent(planner, planner.kind, device=device, batched_forward=batched)
        runs = {b: plan_all(agent, features, tokens, b) for b in sizes}
        ref, _ = runs[1]
        for b, (out, sec) in runs.items():
            dt = (out.trajectory - ref.trajectory).abs().flatten(1).amax(1)                  # (B,)
            ds = (out.score - ref.score).abs().max()
            dc = (out.candidates - ref.candidates).abs().max()
            flips = int((out.selected != ref.selected).sum())
            print(f"{'batched' if batched else 'per-scene':<12}{b:>6}{float(dt.max()):>15.3g}{int((dt > 0).sum()):>8}"
                  f"{int((dt > 1e-3).sum()):>8}{float(ds):>14.3g}{float(dc):>13.3g}{flips:>7}{sec * 1e3:>10.1f}")
    top2 = ref.score.topk(2, dim=1).values if ref.score.shape[1] > 1 else None
    if top2 is not None:
        gap = (top2[:, 0] - top2[:, 1]).sort().values
        print(f"smallest top-2 decision-score gaps: {', '.join(f'{g:.3g}' for g in gap[:5].tolist())}")


if __name__ == "__main__":
    main()
