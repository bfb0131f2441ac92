"""Benchmark: metric-cache build time per scene and scoring time for 256 candidates per scene.

Prints ours next to NAVSIM measured in the same run when `navsim` is importable (its MetricCacheProcessor on
the first --navsim-scenes scenes, and one `pdm_score` call per candidate for --navsim-candidates candidates,
the way NAVSIM evaluates; the installed NAVSIM decides the version: main = v2, tag v1.1 = v1), else next to
the reference figures of issue 3 (NAVSIM on a 2-core machine: 0.6 s/scene cache, 41 ms/candidate, 10.5 s
per 256 candidates), plus the projected single-process time of a navtrain-sized run (100,000 x 256).

Usage: python benchmarks/bench_metric_cache.py [--root DATA_ROOT] [--split mini] [--benchmark v2] [--repeats 3]
       (DATA_ROOT holds navsim_logs/<split>/ and maps/: the fixture by default, or a `cddrive synth` world)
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

from pipelines.pdm.cache import MetricCacheConfig, build_log_contexts  # noqa: E402
from pipelines.pdm.config import get_config  # noqa: E402
from pipelines.pdm.scorer import score_trajectories  # noqa: E402
from pipelines.scenes.filters import SceneFilter, scene_windows  # noqa: E402
from pipelines.scenes.logs import list_logs, read_log  # noqa: E402
from pipelines.scenes.maps import load_map  # noqa: E402

NAVSIM_REF = {"cache_s_per_scene": 0.6, "score_s_per_candidate": 0.041, "score_s_per_256": 10.5}
NAVTRAIN_SCENES, K = 100_000, 256


def navsim_timings(maps_root: Path, log_dicts: dict, windows: list, cands: np.ndarray) -> dict[str, float]:
    """NAVSIM's own metric cache and per-candidate `pdm_score` on the same scenes (needs navsim importable)."""
    from pipelines.pdm.navsim_reference import NavsimReference

    ref = NavsimReference(maps_root)
    t_cache = t_score = 0.0
    for w in windows:
        t = time.perf_counter()
        mc = ref.metric_cache(log_dicts[w.log.name][w.start:w.start + w.num_frames])
        t_cache += time.perf_counter() - t
        t = time.perf_counter()
        for poses in cands:
            ref.score(mc, poses)
        t_score += time.perf_counter() - t
    per_cand = t_score / (len(windows) * len(cands))
    return {"version": ref.version, "cache_s_per_scene": t_cache / len(windows),
            "score_s_per_candidate": per_cand, "score_s_per_256": per_cand * K}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", default=str(REPO.parent / "shared" / "fixtures" / "navsim-mini"))
    ap.add_argument("--split", default="mini")
    ap.add_argument("--benchmark", default="v2", choices=["v1", "v2"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--navsim-scenes", type=int, default=3)
    ap.add_argument("--navsim-candidates", type=int, default=8)
    ap.add_argument("--pdm-closed-memory", default="navsim", choices=["navsim", "per-scene"])
    args = ap.parse_args()
    root = Path(args.root)
    per_log = [scene_windows(read_log(p), SceneFilter(frame_interval=1))
               for p in list_logs(root / "navsim_logs" / args.split)]
    per_log = [ws for ws in per_log if ws]
    windows = [w for ws in per_log for w in ws]
    maps = {w.log.map_location: load_map(root / "maps", w.log.map_location) for w in windows}
    cfg = MetricCacheConfig(args.benchmark, pdm_closed_memory=args.pdm_closed_memory)

    def cache_all():  # as `cache-metrics` builds them: a log at a time, PDM-Closed's memory threaded through
        out = []
        for ws in per_log:
            out += [c for _, c in build_log_contexts(ws, maps[ws[0].log.map_location], cfg)]
        return out

    ctxs = cache_all()  # warm-up (map layers, imports)
    t = time.perf_counter()
    for _ in range(args.repeats):
        ctxs = cache_all()
    cache_s = (time.perf_counter() - t) / (args.repeats * len(windows))
    failed = [c for c in ctxs if isinstance(c, Exception)]
    if failed:
        raise SystemExit(f"{len(failed)} scenes failed to cache, e.g. {failed[0]}")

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

    ref, ref_label = NAVSIM_REF, "NAVSIM (issue 3 reference)"
    if importlib.util.find_spec("navsim") is not None:
        from pipelines.scenes.logs import load_frame_dicts
        sub = windows[:: max(1, len(windows) // args.navsim_scenes)][:args.navsim_scenes]
        dicts = {w.log.name: load_frame_dicts(w.log.path) for w in sub}
        ref = navsim_timings(root / "maps", dicts, sub, vocab[:args.navsim_candidates])
        ref_label = f"NAVSIM {ref['version']} (this run, {len(sub)} scenes)"
        if ref["version"] != args.benchmark:
            ref_label += f" [installed navsim is {ref['version']}]"
    rows = [("metric cache, s / scene", cache_s, ref["cache_s_per_scene"]),
            ("scoring 256 candidates, s / scene", score_s, ref["score_s_per_256"]),
            ("scoring, ms / candidate", 1e3 * score_s / K, 1e3 * ref["score_s_per_candidate"])]
    print(f"{len(windows)} scenes ({args.split}), benchmark {args.benchmark}, pdm_closed_memory "
          f"{args.pdm_closed_memory}, single process")
    print(f"{'':38s} {'cddrive':>10s} {ref_label:>40s} {'speed-up':>9s}")
    for name, ours, theirs in rows:
        print(f"{name:38s} {ours:10.4f} {theirs:40.4f} {theirs / ours:8.1f}x")
    ours_h = NAVTRAIN_SCENES * (cache_s + score_s) / 3600
    ref_h = NAVTRAIN_SCENES * (ref["cache_s_per_scene"] + ref["score_s_per_256"]) / 3600
    print(f"projected navtrain ({NAVTRAIN_SCENES:,} scenes x {K}): cddrive {ours_h:.1f} h, NAVSIM {ref_h:.1f} h "
          f"(one core)")


if __name__ == "__main__":
    main()
