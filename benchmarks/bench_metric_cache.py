"""Benchmark: metric-cache build time per scene and scoring time for 256 candidates per scene.

Prints ours next to NAVSIM's when `navsim` is importable (its MetricCacheProcessor on the same scenes is
not re-run here: use /work/ref/ref_score.py for that), else next to the reference figures of issue 3
(NAVSIM on a 2-core machine: 0.6 s/scene cache, 41 ms/candidate, 10.5 s per 256 candidates), plus the
projected single-process time of a navtrain-sized run (100,000 scenes x 256 candidates).

Usage: python benchmarks/bench_metric_cache.py [--root FIXTURE_ROOT] [--benchmark v2] [--repeats 3]
"""
from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipelines.pdm.cache import MetricCacheConfig, build_context  # noqa: E402
from pipelines.pdm.config import get_config  # noqa: E402
from pipelines.pdm.scorer import score_trajectories  # noqa: E402
from pipelines.scenes.filters import SceneFilter, scene_windows  # noqa: E402
from pipelines.scenes.logs import list_logs, read_log  # noqa: E402
from pipelines.scenes.maps import load_map  # noqa: E402

NAVSIM_REF = {"cache_s_per_scene": 0.6, "score_s_per_candidate": 0.041, "score_s_per_256": 10.5}
NAVTRAIN_SCENES, K = 100_000, 256


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", default=str(REPO.parent / "shared" / "fixtures" / "navsim-mini"))
    ap.add_argument("--split", default="mini")
    ap.add_argument("--benchmark", default="v2", choices=["v1", "v2"])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    root = Path(args.root)
    windows = []
    for p in list_logs(root / "navsim_logs" / args.split):
        windows += scene_windows(read_log(p), SceneFilter(frame_interval=1))
    nmap = load_map(root / "maps", windows[0].log.map_location)
    cfg = MetricCacheConfig(args.benchmark)
    ctxs = [build_context(w, nmap, cfg) for w in windows]  # warm-up (map layers, imports)
    t = time.perf_counter()
    for _ in range(args.repeats):
        ctxs = [build_context(w, nmap, cfg) for w in windows]
    cache_s = (time.perf_counter() - t) / (args.repeats * len(windows))

    rng = np.random.default_rng(0)
    tt = np.arange(1, 9) * 0.5
    speed = rng.uniform(0, 15, K)[:, None]
    curv = rng.normal(0, 0.02, K)[:, None]
    s = speed * tt
    vocab = np.stack([s, 0.5 * curv * s ** 2, curv * s], axis=-1)
    pdm = get_config(args.benchmark)
    score_trajectories(ctxs[0], vocab, 0.5, pdm)
    t = time.perf_counter()
    for _ in range(args.repeats):
        for c in ctxs:
            score_trajectories(c, vocab, 0.5, pdm)
    score_s = (time.perf_counter() - t) / (args.repeats * len(ctxs))

    navsim = importlib.util.find_spec("navsim") is not None
    ref_label = "NAVSIM (importable; figures of issue 3)" if navsim else "NAVSIM (issue 3 reference)"
    rows = [("metric cache, s / scene", cache_s, NAVSIM_REF["cache_s_per_scene"]),
            ("scoring 256 candidates, s / scene", score_s, NAVSIM_REF["score_s_per_256"]),
            ("scoring, ms / candidate", 1e3 * score_s / K, 1e3 * NAVSIM_REF["score_s_per_candidate"])]
    print(f"{len(windows)} scenes ({args.split}), benchmark {args.benchmark}, single process")
    print(f"{'':38s} {'cddrive':>10s} {ref_label:>40s} {'speed-up':>9s}")
    for name, ours, ref in rows:
        print(f"{name:38s} {ours:10.4f} {ref:40.4f} {ref / ours:8.1f}x")
    ours_h = NAVTRAIN_SCENES * (cache_s + score_s) / 3600
    ref_h = NAVTRAIN_SCENES * (NAVSIM_REF["cache_s_per_scene"] + NAVSIM_REF["score_s_per_256"]) / 3600
    print(f"projected navtrain ({NAVTRAIN_SCENES:,} scenes x {K}): cddrive {ours_h:.1f} h, NAVSIM {ref_h:.1f} h "
          f"(one core)")


if __name__ == "__main__":
    main()
