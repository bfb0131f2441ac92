"""Benchmark: `cddrive eval` end to end on synth_test, seconds per scene, next to NAVSIM's scoring cost.

Generates a synthetic world (or uses --root), then times per scene, for each agent asked for:
- the metric cache of the split (built once, fresh directory);
- planning (`Agent.plan`, batched) and scoring (the one NAVSIM-semantics scoring path, all sub-scores, v2 EC);
- the whole `run_eval` call (cache reused, all files written).
Agents: constant-velocity, human, pdm-closed (no inputs needed), vocab-oracle (with --vocab and --targets, or a
small built-in vocabulary scored here), and a trained planner with --checkpoint and --features.

The baseline, measured in the same run when `navsim` is importable: NAVSIM's own MetricCacheProcessor and
`pdm_score` (one call per scene, as run_pdm_score evaluates) on the same scenes. Without navsim, the NAVSIM
figures of `benchmarks/bench_score.py` / `bench_metric_cache.py` on this machine are printed instead (README,
Throughput: 0.193 s (v2) / 0.130 s (v1) per scored trajectory, 0.89 s / 0.59 s per scene of metric cache).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_eval.py [--root WORLD] [--logs 8] [--version v2] [--workers 2]
"""
from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipelines.core.executors import ExecutorConfig  # noqa: E402
from pipelines.evaluate.agents import ConstantVelocityAgent, HumanAgent, PDMClosedAgent, VocabOracleAgent  # noqa: E402
from pipelines.evaluate.bootstrap import BootstrapConfig  # noqa: E402
from pipelines.evaluate.loop import EvalConfig, run_eval  # noqa: E402
from pipelines.pdm import stages  # noqa: E402
from pipelines.scenes.filters import resolve_split  # noqa: E402

#: NAVSIM's code on this machine, from bench_score.py / bench_metric_cache.py (README, Throughput)
NAVSIM_README = {"v2": {"score_s": 0.193, "cache_s": 0.89}, "v1": {"score_s": 0.130, "cache_s": 0.59}}


def small_vocabulary() -> np.ndarray:
    """(45, 8, 3): constant speeds 0..16 m/s x lateral offsets -2..2 m."""
    t = np.arange(1, 9) * 0.5
    out = []
    for v in np.linspace(0, 16, 9):
        for y in np.linspace(-2, 2, 5):
            yy = y * np.clip(t / 3.0, 0, 1)
            out.append(np.stack([v * t, yy, np.arctan2(np.gradient(yy), np.maximum(np.gradient(v * t), 1e-3))], -1))
    return np.asarray(out, dtype=np.float32)


def navsim_baseline(split, maps_root, tokens, poses_by_token, version) -> dict[str, float] | None:
    """NAVSIM's metric cache and pdm_score per scene on the same scenes (None when navsim is absent)."""
    if importlib.util.find_spec("navsim") is None:
        return None
    from pipelines.pdm.navsim_reference import NavsimReference
    from pipelines.scenes.filters import scene_windows
    from pipelines.scenes.logs import list_logs, load_frame_dicts, read_log
    ref = NavsimReference(maps_root)
    if ref.version != version:
        return None
    cache_s = score_s = 0.0
    n = 0
    for path in list_logs(split.log_dir, split.scene_filter.log_names):
        frames = load_frame_dicts(path)
        for w in scene_windows(read_log(path), split.scene_filter):
            if w.token not in poses_by_token:
                continue
            t0 = time.perf_counter()
            mc = ref.metric_cache(frames[w.start:w.start + w.num_frames])
            t1 = time.perf_counter()
            ref.score(mc, poses_by_token[w.token])
            cache_s += t1 - t0
            score_s += time.perf_counter() - t1
            n += 1
    return {"cache_s": cache_s / max(n, 1), "score_s": score_s / max(n, 1), "n": n}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, help="an existing synthetic world (default: generate one)")
    ap.add_argument("--logs", type=int, default=8)
    ap.add_argument("--frames-per-log", type=int, default=40)
    ap.add_argument("--version", default="v2", choices=("v1", "v2"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--agents", default="constant-velocity,human,pdm-closed,vocab-oracle")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_eval_"))
    root = args.root
    if root is None:
        from pipelines.synth.stage import SynthConfig, generate_world
        root = tmp / "world"
        generate_world(SynthConfig(logs=args.logs, frames_per_log=args.frames_per_log, maps=2, lidar=False,
                                   test_fraction=0.5), root, ExecutorConfig(workers=args.workers))
    split = resolve_split("synth_test", root)
    executor = ExecutorConfig(kind="process" if args.workers > 1 else "serial", workers=args.workers)
    cache = tmp / f"cache_{args.version}"
    t0 = time.perf_counter()
    built = stages.build_metric_cache(split, root / "maps", cache, stages.MetricCacheStageConfig(args.version), executor)
    cache_s = (time.perf_counter() - t0) / max(built.n_scenes, 1)
    print(f"synth_test: {built.n_scenes} scenes, metric cache {cache_s * 1e3:.1f} ms/scene "
          f"({args.workers} workers, {args.version})")
    agents = []
    for name in args.agents.split(","):
        if name == "vocab-oracle":
            vocab = small_vocabulary()
            targets = tmp / "targets"
            stages.cache_metrics(split, root / "maps", cache, vocab, targets, stages.MetricCacheStageConfig(args.version),
                                 executor)
            from pipelines.evaluate.sources import load_oracle_targets
            agents.append(VocabOracleAgent(vocab, load_oracle_targets(targets, args.version, vocab)))
        else:
            agents.append({"constant-velocity": ConstantVelocityAgent, "human": HumanAgent,
                           "pdm-closed": PDMClosedAgent}[name]())
    cfg = EvalConfig(args.version, bootstrap=BootstrapConfig(1000))
    rows = []
    cv_poses = None
    for agent in agents:
        t0 = time.perf_counter()
        res = run_eval(split, root / "maps", cache, tmp / agent.name, agent, cfg, executor=executor)
        total = time.perf_counter() - t0
        n = max(res.n_planned, 1)
        rows.append((agent.name, res.n_scenes, res.plan_s / n, res.score_s / n, total / n))
        if agent.name == "constant-velocity":
            import pyarrow.parquet as pq
            t = pq.read_table(res.out_dir / "trajectories.parquet").to_pydict()
            cv_poses = {tok: np.asarray(p) for tok, p in zip(t["token"], t["poses"])}
    print(f"\n{'agent':<18}{'scenes':>7}{'plan ms/sc':>12}{'score ms/sc':>13}{'eval ms/sc':>12}")
    for name, n, p, s, e in rows:
        print(f"{name:<18}{n:>7}{p * 1e3:>12.1f}{s * 1e3:>13.1f}{e * 1e3:>12.1f}")
    print(f"end to end incl. the metric cache (constant velocity): "
          f"{(cache_s + rows[0][4]) * 1e3:.1f} ms/scene" if rows else "")
    ref = navsim_baseline(split, root / "maps", list(cv_poses or {}), cv_poses or {}, args.version) if cv_poses else None
    if ref:
        print(f"NAVSIM measured in this run on {ref['n']} of these scenes: metric cache {ref['cache_s'] * 1e3:.0f} "
              f"ms/scene, pdm_score {ref['score_s'] * 1e3:.0f} ms/scene "
              f"-> cddrive {ref['cache_s'] / cache_s:.1f}x / {ref['score_s'] / rows[0][3]:.1f}x faster")
    else:
        r = NAVSIM_README[args.version]
        print(f"NAVSIM (not importable here; its figures on this machine from bench_score / bench_metric_cache): "
              f"metric cache {r['cache_s'] * 1e3:.0f} ms/scene, scoring one trajectory {r['score_s'] * 1e3:.0f} "
              f"ms/scene -> {r['cache_s'] + r['score_s']:.2f} s/scene for the scoring part")
    print(f"outputs under {tmp}")


if __name__ == "__main__":
    main()
